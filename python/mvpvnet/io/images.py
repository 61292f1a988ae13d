"""Image files read and written through bytes (``np.fromfile`` + ``cv2.imdecode``, ``cv2.imencode`` +
a Python write), so that any path the operating system accepts works: OpenCV's own file functions
take a C string and fail, or crash, on paths that hold non-UTF-8 bytes."""
from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["imread", "imwrite", "image_size"]

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# the other formats of the image suffixes a frame folder takes (JPEG, BMP, TIFF)
OTHER_SIGNATURES = (b"\xff\xd8\xff", b"BM", b"II*\x00", b"MM\x00*")


def imread(path, flags=None):
    """``cv2.imread(path, flags)`` for any path: the decoded array, or None when the file holds no
    image OpenCV can decode. OSError when the file cannot be read (missing, permissions)."""
    import cv2
    if flags is None:
        flags = cv2.IMREAD_COLOR
    data = np.fromfile(Path(path), dtype=np.uint8)
    if data.size == 0:
        return None
    return cv2.imdecode(data, flags)


def imwrite(path, img, params=()) -> bool:
    """``cv2.imwrite(path, img)`` for any path (the format from the suffix, ``.png`` when it has none
    OpenCV knows). Returns False when OpenCV cannot encode the image; OSError when the write fails."""
    import cv2
    path = Path(path)
    ext = path.suffix or ".png"
    try:
        ok, buf = cv2.imencode(ext, img, list(params))
    except cv2.error:
        return False
    if not ok:
        return False
    with open(path, "wb") as f:
        f.write(buf.tobytes())
    return True


def image_size(path) -> tuple[int, int] | None:
    """(width, height) of an image file as cheaply as its format allows: a PNG's from its header, a file
    of no known format by decoding it; None for a JPEG, BMP or TIFF (their decoded size can depend on the
    EXIF orientation, so only decoding tells). ValueError naming the file when it is empty or holds no
    image; OSError when it cannot be read."""
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(24)
    if not head:
        raise ValueError(f"{path}: empty file, not an image")
    if head.startswith(PNG_SIGNATURE):
        if len(head) < 24 or head[12:16] != b"IHDR":
            raise ValueError(f"{path}: damaged PNG (no IHDR header)")
        return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    if head.startswith(OTHER_SIGNATURES):
        return None
    img = imread(path)
    if img is None:
        raise ValueError(f"{path}: not an image OpenCV can read")
    return img.shape[1], img.shape[0]
