"""Image files read and written through bytes (``np.fromfile`` + ``cv2.imdecode``, ``cv2.imencode`` +
a Python write), so that any path the operating system accepts works: OpenCV's own file functions
take a C string and fail, or crash, on paths that hold non-UTF-8 bytes."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["imread", "imwrite"]


def imread(path, flags=None):
    """``cv2.imread(path, flags)`` for any path: the decoded array, or None when the file holds no
    image OpenCV can decode. OSError when the file cannot be read (missing, permissions)."""
    import cv2
    if flags is None:
        flags = cv2.IMREAD_COLOR
    data = np.fromfile(os.fspath(path) if not isinstance(path, Path) else path, dtype=np.uint8)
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
