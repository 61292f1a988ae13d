"""ResNet18/34 backbones in plain PyTorch (output stride 8 or 16, a width factor), keeping torchvision's
parameter names so that a torchvision ResNet ``state_dict`` loads as it is, and torchvision's ImageNet
weights by URL."""
from __future__ import annotations

import os
from typing import Sequence

import torch
from torch import nn

__all__ = ["BACKBONE_LAYERS", "stage_channels", "ResNetBackbone", "IMAGENET_URLS", "imagenet_weights_path"]

BACKBONE_LAYERS = {"resnet18": (2, 2, 2, 2), "resnet34": (3, 4, 6, 3)}


class _BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1, dilation: int = 1, downsample=None):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, padding=dilation, dilation=dilation, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, padding=dilation, dilation=dilation, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


def stage_channels(width: float) -> tuple[int, int, int, int]:
    """Channels of the four ResNet stages for a width multiplier (1.0: torchvision's 64, 128, 256, 512)."""
    return tuple(max(8, int(round(c * width / 8.0)) * 8) for c in (64, 128, 256, 512))


class ResNetBackbone(nn.Module):
    """ResNet18/34 with output stride 8 (default) or 16.

    Stride 8: layer3 and layer4 keep stride 1 and dilate by 2 and 4 (PVNet's backbone). Stride 16: layer3
    strides as in torchvision and layer4 dilates by 2 -- a quarter of layer4's arithmetic.
    ``width`` scales every stage's channels (1.0 = torchvision; smaller is the CPU-sized variant).
    Parameter names match torchvision's ``resnet18`` / ``resnet34`` (without ``fc``). ``forward``
    returns the features at 1/2 (after conv1), 1/4 (layer1), 1/8 (layer2) and the final layer4 output
    (1/8 or 1/16).
    """

    def __init__(self, layers: Sequence[int], in_channels: int = 3, width: float = 1.0, output_stride: int = 8):
        super().__init__()
        if output_stride not in (8, 16):
            raise ValueError(f"output_stride: expected 8 or 16, got {output_stride!r}")
        c1, c2, c3, c4 = stage_channels(width)
        self.channels = (c1, c2, c3, c4)
        self.inplanes = c1
        self.dilation = 1
        self.conv1 = nn.Conv2d(in_channels, c1, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(c1)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = self._make_layer(c1, layers[0])
        self.layer2 = self._make_layer(c2, layers[1], stride=2)
        self.layer3 = self._make_layer(c3, layers[2], stride=2, dilate=output_stride == 8)
        self.layer4 = self._make_layer(c4, layers[3], stride=2, dilate=True)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def _make_layer(self, planes: int, blocks: int, stride: int = 1, dilate: bool = False) -> nn.Sequential:
        # torchvision's replace_stride_with_dilation: the first block keeps the previous dilation.
        previous_dilation = self.dilation
        if dilate:
            self.dilation *= stride
            stride = 1
        downsample = None
        if stride != 1 or self.inplanes != planes:
            downsample = nn.Sequential(
                nn.Conv2d(self.inplanes, planes, 1, stride, bias=False), nn.BatchNorm2d(planes)
            )
        mods = [_BasicBlock(self.inplanes, planes, stride, previous_dilation, downsample)]
        self.inplanes = planes
        mods += [_BasicBlock(planes, planes, dilation=self.dilation) for _ in range(1, blocks)]
        return nn.Sequential(*mods)

    def forward(self, x):
        x2s = self.relu(self.bn1(self.conv1(x)))
        x4s = self.layer1(self.maxpool(x2s))
        x8s = self.layer2(x4s)
        x32 = self.layer4(self.layer3(x8s))
        return x2s, x4s, x8s, x32


# torchvision's IMAGENET1K_V1 weights; the 8 hex digits are the start of the file's SHA-256 (checked on download)
IMAGENET_URLS = {
    "resnet18": "https://download.pytorch.org/models/resnet18-f37072fd.pth",
    "resnet34": "https://download.pytorch.org/models/resnet34-b627a593.pth",
}


def imagenet_weights_path(backbone: str, timeout_s: float = 10.0) -> str:
    """Local path of torchvision's ImageNet weights for ``backbone``, downloaded once (hash checked) into
    ``torch.hub.get_dir()/checkpoints``. Offline, raises ValueError at once naming the URL and the
    ``model.pretrained=PATH`` alternative."""
    from urllib.parse import urlparse
    if backbone not in IMAGENET_URLS:
        raise ValueError(f"pretrained: no ImageNet weights known for {backbone!r}")
    url = IMAGENET_URLS[backbone]
    cached = os.path.join(torch.hub.get_dir(), "checkpoints", os.path.basename(urlparse(url).path))
    if os.path.isfile(cached):
        return cached
    hint = (f"pretrained: could not download the ImageNet weights {url} ({{}}); fetch that file on a machine "
            f"with internet access and pass model.pretrained=PATH, or put it at {cached}")
    import socket
    host = urlparse(url).hostname
    try:  # a quick reachability test, so an offline machine fails at once instead of hanging
        socket.create_connection((host, 443), timeout=timeout_s).close()
    except OSError as exc:
        raise ValueError(hint.format(f"{host} unreachable: {exc}")) from None
    try:
        torch.hub.load_state_dict_from_url(url, map_location="cpu", check_hash=True, progress=True)
    except Exception as exc:  # urllib/hash errors: report them as the user's next step, not a traceback
        raise ValueError(hint.format(f"{type(exc).__name__}: {exc}")) from None
    return cached
