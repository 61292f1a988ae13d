"""An inference copy of a network: every BatchNorm folded into the convolution before it, channels-last.

``inference_copy(net)`` is what ``Predictor`` runs (``optimize=True``): an eval-mode deep copy whose
``Conv2d -> BatchNorm2d`` pairs are one ``Conv2d`` (weights scaled by gamma / sqrt(var + eps), the bias
absorbing the shift) and the ``BatchNorm2d`` an ``Identity``; with ``channels_last`` its weights are in
NHWC order, which oneDNN's CPU convolutions and cuDNN's tensor cores run faster. The arithmetic is the
network's own to float rounding (tests/test_nets.py compares it with the unfused network).
"""
from __future__ import annotations

import copy

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

__all__ = ["fuse_conv_bn", "inference_copy"]

# attribute pairs (convolution, the batch norm its output goes through next) of modules that are not
# Sequential: the ResNet block and stem of mvpvnet.nets.pvnet
_NAMED_PAIRS = (("conv1", "bn1"), ("conv2", "bn2"))


def _foldable(conv, bn) -> bool:
    return (isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d) and bn.track_running_stats
            and bn.running_mean is not None and conv.out_channels == bn.num_features)


def _fuse_in_place(module: nn.Module) -> int:
    n = 0
    if isinstance(module, nn.Sequential):
        keys = list(module._modules)
        for a, b in zip(keys, keys[1:]):
            if _foldable(module._modules[a], module._modules[b]):
                module._modules[a] = fuse_conv_bn_eval(module._modules[a], module._modules[b])
                module._modules[b] = nn.Identity()
                n += 1
    else:
        for conv_name, bn_name in _NAMED_PAIRS:
            conv, bn = getattr(module, conv_name, None), getattr(module, bn_name, None)
            if _foldable(conv, bn):
                setattr(module, conv_name, fuse_conv_bn_eval(conv, bn))
                setattr(module, bn_name, nn.Identity())
                n += 1
    for child in module.children():
        n += _fuse_in_place(child)
    return n


def fuse_conv_bn(net: nn.Module) -> tuple[nn.Module, int]:
    """(an eval-mode copy of ``net`` with its Conv2d -> BatchNorm2d pairs folded, the number folded).
    ``net`` itself is not changed."""
    out = copy.deepcopy(net).eval()
    return out, _fuse_in_place(out)


def inference_copy(net: nn.Module, channels_last: bool = True) -> nn.Module:
    """``fuse_conv_bn(net)``'s copy, gradients off, in channels-last memory order when asked."""
    out, _ = fuse_conv_bn(net)
    for p in out.parameters():
        p.requires_grad_(False)
    if channels_last:
        out = out.to(memory_format=torch.channels_last)
    return out
