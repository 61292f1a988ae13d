"""The generator's image encoders and atomic PNG writes (:func:`mvpvnet.io.files.atomic_write_bytes`)."""
from __future__ import annotations

import os

import cv2
import numpy as np

from ...io.files import atomic_write_bytes

__all__ = ["atomic_write_png", "encode_png", "encode_exr_depth"]


def encode_png(image: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB or (H, W) uint8 gray -> PNG bytes (cv2 stores BGR)."""
    img = np.ascontiguousarray(image)
    if img.ndim == 3:
        img = img[:, :, ::-1]
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img))
    if not ok:  # pragma: no cover - cv2 failure
        raise RuntimeError("cv2.imencode failed")
    return buf.tobytes()


def atomic_write_png(path, image: np.ndarray) -> None:
    atomic_write_bytes(path, encode_png(image))


def encode_exr_depth(depth_m: np.ndarray, channel: str = "D") -> bytes:
    """(H, W) float32 -> bytes of an uncompressed scanline OpenEXR file with one FLOAT channel."""
    import struct

    d = np.ascontiguousarray(depth_m, "<f4")
    if d.ndim != 2:
        raise ValueError(f"depth_m: expected (H, W), got {d.shape}")
    h, w = d.shape

    def attr(name, typ, payload):
        return name.encode() + b"\0" + typ.encode() + b"\0" + struct.pack("<i", len(payload)) + payload

    chlist = channel.encode() + b"\0" + struct.pack("<iB3xii", 2, 0, 1, 1) + b"\0"
    box = struct.pack("<iiii", 0, 0, w - 1, h - 1)
    header = (struct.pack("<ii", 20000630, 2) + attr("channels", "chlist", chlist)
              + attr("compression", "compression", b"\0") + attr("dataWindow", "box2i", box)
              + attr("displayWindow", "box2i", box) + attr("lineOrder", "lineOrder", b"\0")
              + attr("pixelAspectRatio", "float", struct.pack("<f", 1.0))
              + attr("screenWindowCenter", "v2f", struct.pack("<ff", 0.0, 0.0))
              + attr("screenWindowWidth", "float", struct.pack("<f", 1.0)) + b"\0")
    line_bytes = 4 * w
    first = len(header) + 8 * h
    offsets = struct.pack(f"<{h}Q", *(first + y * (8 + line_bytes) for y in range(h)))
    lines = b"".join(struct.pack("<ii", y, line_bytes) + d[y].tobytes() for y in range(h))
    return header + offsets + lines
