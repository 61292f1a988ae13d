"""Devices and numeric precision: the checks every entry point shares (Predictor, training, the CLIs)."""
from __future__ import annotations

import contextlib

import torch

__all__ = ["check_device", "select_precision"]


def check_device(device, name: str = "device") -> torch.device:
    """``device`` as a torch.device, refused with a ValueError naming ``name`` when it is not a device
    name or names a CUDA device this machine does not have."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise ValueError(f"{name}: expected cpu, cuda or cuda:N, got {device!r}") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"{name}: {device!r} asked for, but CUDA is not available on this machine "
                             f"(use cpu)")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"{name}: {device!r} asked for, but this machine has "
                             f"{torch.cuda.device_count()} CUDA device(s)")
    return dev


def select_precision(requested: str, device: torch.device) -> torch.dtype | None:
    """Autocast dtype for training: bf16 on CPUs with native bf16 (AVX512-BF16 / AMX), fp16 AMP on CUDA,
    None (fp32) otherwise. ``requested`` in auto | fp32 | bf16 | fp16."""
    if requested == "fp32":
        return None
    if requested == "bf16":
        return torch.bfloat16
    if requested == "fp16":
        if device.type != "cuda":
            raise ValueError(f"config key 'train.precision': fp16 needs a CUDA device, the run is on {device.type} "
                             f"(use bf16 or fp32)")
        return torch.float16
    if requested != "auto":
        raise ValueError(f"train.precision must be auto, fp32, bf16 or fp16, got {requested!r}")
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    cpu = getattr(torch, "cpu", None)
    native = False
    for probe in ("_is_avx512_bf16_supported", "_is_amx_tile_supported"):
        fn = getattr(cpu, probe, None)
        if fn is not None:
            with contextlib.suppress(RuntimeError):
                native = native or bool(fn())
    return torch.bfloat16 if native else None
