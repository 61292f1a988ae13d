"""PVNet networks in plain PyTorch: a ResNet18/34 backbone (:mod:`.resnet`) and the PVNet decoder.

``PVNet(views=1)`` is the mono network (3-channel RGB in, one view out); ``PVNet(views=2)`` the stereo
network (left and right RGB stacked into 6 channels, segmentation and vector field for both views out).
The backbone keeps torchvision's ResNet parameter names, so a torchvision ResNet ``state_dict`` saved to
a file loads with ``pretrained=path``.
"""
from __future__ import annotations

import os
import pickle
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .resnet import BACKBONE_LAYERS, ResNetBackbone, imagenet_weights_path

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "normalize_rgb", "PVNetOutput", "PVNet", "count_parameters"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

_FLOAT_IMAGE_MAX = 1.5  # a float image above this holds 0-255 values, not [0, 1]


def _check_unit_range(peak: float) -> None:
    if peak > _FLOAT_IMAGE_MAX:
        raise ValueError(f"images: float values must lie in [0, 1], got a maximum of {peak:g} (a 0-255 image: "
                         f"divide it by 255, or pass it as uint8)")


_UINT8_TABLE = (np.arange(256, dtype=np.float32)[None] / np.float32(255.0) - np.asarray(IMAGENET_MEAN, np.float32)[:, None]) \
    / np.asarray(IMAGENET_STD, np.float32)[:, None]  # (3, 256): normalize_rgb of every uint8 value per channel


def normalize_rgb(images) -> torch.Tensor:
    """RGB images -> ImageNet-normalised float32 tensor (B, 3, H, W).

    images: numpy array or tensor, (B, H, W, 3) or (H, W, 3) channel-last, or a tensor (B, 3, H, W) /
    (3, H, W) channel-first. uint8 values are divided by 255; float values must already be in [0, 1]
    (ValueError for a float image whose maximum exceeds 1.5: one holding 0-255 values).
    A tensor keeps its device. Channel-last is assumed for numpy input and for tensors whose last dim is 3
    and second dim is not 3.
    """
    if isinstance(images, np.ndarray):
        if images.ndim not in (3, 4) or images.shape[-1] != 3:
            raise ValueError(f"images: expected numpy (B, H, W, 3) or (H, W, 3) RGB, got shape {images.shape}")
        # numpy, single-threaded: torch's thread pool costs more than the arithmetic on data-loader-sized images
        if images.dtype == np.uint8:  # a table of the 256 values per channel: the same float32 arithmetic, 8x faster
            x = images[None] if images.ndim == 3 else images
            out = np.empty((x.shape[0], 3, x.shape[1], x.shape[2]), np.float32)
            for c in range(3):
                np.take(_UINT8_TABLE[c], x[..., c], out=out[:, c])
            return torch.from_numpy(out)
        elif np.issubdtype(images.dtype, np.floating):
            x = images.astype(np.float32, copy=False)
            _check_unit_range(float(np.nanmax(x)) if x.size else 0.0)
        else:
            raise ValueError(f"images: expected uint8 or float values, got {images.dtype}")
        x = (x - np.asarray(IMAGENET_MEAN, np.float32)) / np.asarray(IMAGENET_STD, np.float32)
        x = x[None] if x.ndim == 3 else x
        return torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))
    elif isinstance(images, torch.Tensor):
        x = images
        if x.ndim not in (3, 4):
            raise ValueError(f"images: expected 3 or 4 dims, got shape {tuple(x.shape)}")
        c_first = x.shape[-3] == 3
        c_last = x.shape[-1] == 3
        if not (c_first or c_last):
            raise ValueError(f"images: expected 3 colour channels first or last, got shape {tuple(x.shape)}")
        channel_last = c_last and not c_first
    else:
        raise ValueError(f"images: expected a numpy array or torch tensor, got {type(images).__name__}")
    if x.ndim == 3:
        x = x.unsqueeze(0)
    if channel_last:
        x = x.permute(0, 3, 1, 2)
    if x.dtype == torch.uint8:
        x = x.float() / 255.0
    elif x.is_floating_point():
        x = x.float()
        _check_unit_range(float(x.nan_to_num(0.0).max()) if x.numel() else 0.0)
    else:
        raise ValueError(f"images: expected uint8 or float values, got {x.dtype}")
    mean = torch.tensor(IMAGENET_MEAN, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return ((x - mean) / std).contiguous()


class PVNetOutput(NamedTuple):
    """Raw network outputs (no decoding).

    seg: (B, V, 2, H, W) background/object logits.
    vector_field: (B, V, K, 2, H, W) per-pixel (dx, dy) towards each keypoint, px directions (x right,
        y down), trained to unit length; not normalised here.
    """

    seg: torch.Tensor
    vector_field: torch.Tensor


def _conv_bn_lrelu(cin: int, cout: int, k: int = 3) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, 1, k // 2, bias=False), nn.BatchNorm2d(cout), nn.LeakyReLU(0.1, inplace=True)
    )


class PVNet(nn.Module):
    """PVNet with a ResNet18/34 backbone (output stride 8) for ``views`` stacked RGB images.

    Args:
        num_keypoints: K, keypoints per view (8 FPS + centre = 9 by default).
        backbone: "resnet18" or "resnet34".
        views: 1 (mono, 3-channel input) or 2 (stereo: left channels 0-2, right 3-5).
        pretrained: path of a torchvision-layout ResNet ``state_dict`` (``torch.save(resnet.state_dict())``),
            ``"imagenet"`` for torchvision's published weights (downloaded once), or None to train from scratch. For views=2 the 3-channel conv1 kernel is repeated per view and
            divided by the number of views, so a stacked pair of identical images sees the same response.
        width: channel multiplier of every stage and of the decoder (1.0 = the thesis network; e.g. 0.25
            for the CPU-sized variant, which then trains from scratch).
        output_stride: 8 (the thesis network: layer3/layer4 dilated) or 16 (layer3 strided: the CPU-sized
            variant; the decoder upsamples once more).
        head_stride: 1 (the thesis network: the decoder's last 3x3 convolution at full resolution) or 2
            (that convolution at 1/2 resolution and its outputs upsampled: the CPU-sized variant's
            lighter head, about half of the arithmetic of a small training crop).

    ``forward(x)``: x float32 (B, 3*views, H, W) ImageNet-normalised RGB, any H, W (padded to a multiple of
    the output stride and cropped back). Returns ``PVNetOutput(seg (B,V,2,H,W), vector_field (B,V,K,2,H,W))``.
    """

    def __init__(self, num_keypoints: int = 9, backbone: str = "resnet18", views: int = 1, pretrained=None,
                 width: float = 1.0, output_stride: int = 8, head_stride: int = 1):
        super().__init__()
        if not isinstance(num_keypoints, int) or num_keypoints < 1:
            raise ValueError(f"num_keypoints: expected a positive int, got {num_keypoints!r}")
        if backbone not in BACKBONE_LAYERS:
            raise ValueError(f"backbone: expected one of {sorted(BACKBONE_LAYERS)}, got {backbone!r}")
        if views not in (1, 2):
            raise ValueError(f"views: expected 1 or 2, got {views!r}")
        if not isinstance(width, (int, float)) or isinstance(width, bool) or not 0.125 <= float(width) <= 1.0:
            raise ValueError(f"width: expected a number in [0.125, 1], got {width!r}")
        self.num_keypoints = num_keypoints
        self.views = views
        self.backbone_name = backbone
        self.width = float(width)
        self.output_stride = int(output_stride)
        if head_stride not in (1, 2):
            raise ValueError(f"head_stride: expected 1 or 2, got {head_stride!r}")
        self.head_stride = int(head_stride)
        cin = 3 * views
        self.backbone = ResNetBackbone(BACKBONE_LAYERS[backbone], in_channels=cin, width=self.width,
                                       output_stride=self.output_stride)
        c1, c2, _, c4 = self.backbone.channels
        # the decoder is never narrower than the thesis net's last stage (32): 2 + 2K outputs per pixel
        # come from it, and a narrower one is what starves the vector field of the CPU-sized variant
        d8, d4, d2 = (max(32, int(round(c * self.width / 8.0)) * 8) for c in (128, 64, 32))
        head = c2 * 2  # 256 at full width
        self.head8s = nn.Sequential(nn.Conv2d(c4, head, 3, 1, 1, bias=False), nn.BatchNorm2d(head), nn.ReLU(True))
        self.conv8s = _conv_bn_lrelu(head + c2, d8)
        self.conv4s = _conv_bn_lrelu(d8 + c1, d4)
        self.conv2s = _conv_bn_lrelu(d4 + c1, d2)
        self.convraw = nn.Sequential(
            _conv_bn_lrelu(d2 + cin, d2), nn.Conv2d(d2, views * (2 + 2 * num_keypoints), 1, 1)
        )
        if pretrained is not None:
            self.load_backbone(pretrained)

    @property
    def config(self) -> dict:
        """Keyword arguments that rebuild this network (without weights): ``PVNet(**net.config)``."""
        cfg = {"num_keypoints": self.num_keypoints, "backbone": self.backbone_name, "views": self.views}
        # the CPU-sized variant's knobs are stored only when they differ from the thesis network
        if self.width != 1.0:
            cfg["width"] = self.width
        if self.output_stride != 8:
            cfg["output_stride"] = self.output_stride
        if self.head_stride != 1:
            cfg["head_stride"] = self.head_stride
        return cfg

    def load_backbone(self, path) -> None:
        """Load a torchvision-layout ResNet ``state_dict`` file into the backbone (``fc.*`` is ignored); an mvpvnet
        checkpoint's network goes in with :meth:`load_pvnet` instead.

        ``path="imagenet"``: torchvision's published ImageNet weights of this backbone, fetched once into
        the torch hub cache (see :func:`imagenet_weights_path`).
        """
        if isinstance(path, str) and path == "imagenet":
            if self.width != 1.0:
                raise ValueError(f"pretrained: ImageNet weights exist for width 1 only, this network has width {self.width}")
            path = imagenet_weights_path(self.backbone_name)
        if not isinstance(path, (str, os.PathLike)) or not os.path.isfile(path):
            raise ValueError(f"pretrained: no such file {path!r}")
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError:  # an mvpvnet checkpoint holds numpy arrays beside the weights
            raise ValueError(f"pretrained: {path} is not a torchvision state_dict (an mvpvnet checkpoint? "
                             f"its weights go in with load_pvnet)") from None
        if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
            state = state["state_dict"]
        if not isinstance(state, dict):
            raise ValueError(f"pretrained: {path} does not hold a state_dict")
        state = {k[len("module."):] if k.startswith("module.") else k: v for k, v in state.items()}
        state = {k: v for k, v in state.items() if not k.startswith("fc.")}
        own = self.backbone.state_dict()
        missing = sorted(set(own) - set(state))
        unexpected = sorted(set(state) - set(own))
        if missing or unexpected:
            raise ValueError(
                f"pretrained: {path} is not a torchvision {self.backbone_name} state_dict "
                f"(missing {missing[:4]}, unexpected {unexpected[:4]})"
            )
        w = state["conv1.weight"]
        if w.shape[1] == 3 and self.views > 1:
            state["conv1.weight"] = w.repeat(1, self.views, 1, 1) / self.views
        for k, v in state.items():
            if v.shape != own[k].shape:
                raise ValueError(f"pretrained: {path}: {k} has shape {tuple(v.shape)}, expected {tuple(own[k].shape)}")
        self.backbone.load_state_dict(state)

    def load_pvnet(self, state: dict, config: dict, source: str = "pretrained") -> None:
        """Every layer from a trained PVNet (an mvpvnet checkpoint's ``model_state`` and ``model_config``) of the
        same backbone, width, strides and keypoints, with 1 view or this network's number.

        From a mono network into a stereo one, the layers that see the input image take its 3-channel kernels
        repeated per view and divided by the views, and the output layer repeats its rows per view: on a pair
        of identical images both views' outputs are the mono network's on that image. What the stereo network
        then learns is which view an object is in, not what the object looks like. (Unequal shares per view,
        3/4 and 1/4, trained no better: benchmarks/RESULTS.md, "Stereo from a mono network".)
        """
        mine = {k: v for k, v in self.config.items() if k != "views"}
        theirs = {k: v for k, v in dict(config).items() if k != "views"}
        if mine != theirs or config.get("views", 1) not in (1, self.views):
            raise ValueError(f"pretrained: {source} holds a PVNet {dict(config)}, this network is {self.config}: "
                             f"backbone, width, strides and keypoints must agree, views be 1 or {self.views}")
        V, own = self.views, self.state_dict()
        state = dict(state)
        if config.get("views", 1) != V:
            w = state["backbone.conv1.weight"]
            state["backbone.conv1.weight"] = w.repeat(1, V, 1, 1) / V
            w = state["convraw.0.0.weight"]
            d2 = w.shape[1] - 3
            state["convraw.0.0.weight"] = torch.cat([w[:, :d2], w[:, d2:].repeat(1, V, 1, 1) / V], 1)
            for key in ("convraw.1.weight", "convraw.1.bias"):  # rows: seg (2) per view, then 2K per view
                w = state[key]
                state[key] = torch.cat([w[:2]] * V + [w[2:]] * V, 0)
        for k, v in state.items():
            if k in own and v.shape != own[k].shape:
                raise ValueError(f"pretrained: {source}: {k} has shape {tuple(v.shape)}, expected {tuple(own[k].shape)}")
        missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
        if missing or unexpected:
            raise ValueError(f"pretrained: {source}: not this network's layers (missing {missing[:4]}, "
                             f"unexpected {unexpected[:4]})")
        self.load_state_dict(state)

    # TorchScript compiles forward (mvpvnet.predict.export); the config dict stays Python-only
    __jit_unused_properties__ = ["config"]

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The network up to its 1/4-resolution decoder features, over the whole image: what :meth:`decode` needs.

        x: (B, 3*views, H, W). Returns (x2s (B, c1, H'/2, W'/2) stem features, f4s (B, d4, H'/4, W'/4) decoder
        features, xp (B, 3*views, H', W') the input) for the input padded to H' x W', multiples of the output stride.
        """
        H, W = x.shape[2], x.shape[3]
        m = self.output_stride
        ph, pw = (m - H % m) % m, (m - W % m) % m
        # replicate, not zeros: a zero (mean-grey) band at the border is an edge the network never saw in
        # training; padded unconditionally (by 0 rows on a multiple) so exported graphs keep a dynamic size
        xp = F.pad(x, [0, pw, 0, ph], mode="replicate")
        x2s, x4s, x8s, x32 = self.backbone(xp)
        top = self.head8s(x32)
        if m == 16:
            top = F.interpolate(top, scale_factor=2.0, mode="bilinear", align_corners=False)
        fm = self.conv8s(torch.cat([top, x8s], 1))
        fm = F.interpolate(fm, scale_factor=2.0, mode="bilinear", align_corners=False)
        return x2s, self.conv4s(torch.cat([fm, x4s], 1)), xp

    def decode(self, x2s: torch.Tensor, f4s: torch.Tensor, xp: torch.Tensor) -> torch.Tensor:
        """The rest of the decoder on :meth:`encode`'s outputs, or on one region of them (a region 4h x 4w px of
        the image: x2s (B, c1, 2h, 2w), f4s (B, d4, h, w), xp (B, 3*views, 4h, 4w)): (B, views*(2+2K), 4h, 4w),
        every output of the region. Two 3x3 convolutions and three bilinear upsamplings: a region's outputs are
        the whole image's except within 8 px of a side of the region that is not the image's."""
        fm = F.interpolate(f4s, scale_factor=2.0, mode="bilinear", align_corners=False)
        fm = self.conv2s(torch.cat([fm, x2s], 1))
        if self.head_stride == 1:
            fm = F.interpolate(fm, scale_factor=2.0, mode="bilinear", align_corners=False)
            return self.convraw(torch.cat([fm, xp], 1))
        # the full-resolution 3x3 convolution is over half of a CPU training step: run it at 1/2 and
        # upsample its 2 + 2K outputs instead of its 32 input channels
        out = self.convraw(torch.cat([fm, F.avg_pool2d(xp, 2)], 1))
        return F.interpolate(out, scale_factor=2.0, mode="bilinear", align_corners=False)

    def forward(self, x: torch.Tensor) -> PVNetOutput:
        if not torch.jit.is_scripting():
            if not isinstance(x, torch.Tensor) or x.ndim != 4 or x.shape[1] != 3 * self.views:
                shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
                raise ValueError(f"x: expected (B, {3 * self.views}, H, W) tensor, got {shape}")
        H, W = x.shape[2], x.shape[3]
        x2s, f4s, xp = self.encode(x)
        return self.split_outputs(self.decode(x2s, f4s, xp)[:, :, :H, :W])

    def split_outputs(self, out: torch.Tensor) -> PVNetOutput:
        """:meth:`decode`'s (B, views*(2+2K), H, W) outputs as ``PVNetOutput``."""
        B, H, W = out.shape[0], out.shape[2], out.shape[3]
        V, K = self.views, self.num_keypoints
        seg = out[:, : 2 * V].reshape(B, V, 2, H, W)
        vector_field = out[:, 2 * V :].reshape(B, V, K, 2, H, W)
        return PVNetOutput(seg, vector_field)


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters (elements) of ``module``."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)
