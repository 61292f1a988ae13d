"""Frame sources of :func:`mvpvnet.predict.folder.predict_folder`: one image pair, a folder of pairs (or a
TOD-layout folder, whose data_params.pbtxt gives the camera), or stereo / side-by-side videos."""
from __future__ import annotations

import os
import re
import shutil
import sys
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from ..io.images import image_size, imread

__all__ = ["Frame", "FrameSource", "read_rgb", "pair_source", "tod_camera", "folder_source", "video_source",
           "open_source", "check_frame", "check_files", "IMAGE_EXT"]

IMAGE_EXT = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


# ------------------------------------------------------------------------------------------ frames
@dataclass
class Frame:
    """One input frame: RGB uint8 images (right None in mono), a name for the output files, the BOP ids."""
    index: int
    name: str
    left: np.ndarray
    right: np.ndarray | None
    scene_id: int = 0
    im_id: int = 0
    files: tuple = ()


@dataclass
class FrameSource:
    """An iterable of :class:`Frame` with a length when known (the progress bar's total)."""
    frames: Iterable
    length: int | None
    description: str
    camera: object = None  # (K (3,3), baseline m) of the images when the source knows it (TOD data_params)
    images: tuple = ()  # (left, right or None) image paths of each frame of a file source, for check_files

    def __iter__(self) -> Iterator[Frame]:
        return iter(self.frames)

    def __len__(self) -> int:
        return self.length or 0


def read_rgb(path) -> np.ndarray:
    """An image file -> (H, W, 3) uint8 RGB; ValueError naming the file when it cannot be read."""
    import cv2
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such image file")
    try:
        img = imread(path, cv2.IMREAD_COLOR)
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the file ({exc.strerror or exc})") from None
    if img is None:
        raise ValueError(f"{path}: not an image OpenCV can read")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def pair_source(left, right=None) -> FrameSource:
    """One pair (or, in mono, one left image)."""
    left = Path(left)
    right = None if right is None else Path(right)
    for p, name in ((left, "left"), (right, "right")):
        if p is not None and not p.is_file():
            raise ValueError(f"{name}: no such image file {p}")
    stem = re.sub(r"_L$", "", left.stem)

    def gen():
        yield Frame(0, stem, read_rgb(left), None if right is None else read_rgb(right), 0, 0,
                    (str(left),) + (() if right is None else (str(right),)))
    return FrameSource(gen(), 1, f"pair {left.name}", images=((left, right),))


def tod_camera(folder: Path):
    """(K, baseline) from the first data_params.pbtxt under ``folder`` (TOD layout), else None."""
    params = sorted(folder.rglob("data_params.pbtxt"))
    if not params:
        return None
    from ..data.tod_proto import parse_data_params
    try:
        cam = parse_data_params(params[0]).camera
    except ValueError as e:
        raise ValueError(f"{params[0]}: {e}") from None
    return np.asarray(cam.K, np.float64), float(cam.baseline), (int(cam.resx), int(cam.resy)), str(params[0])


def folder_source(folder, need_right: bool = True) -> FrameSource:
    """Every ``*_L.<ext>`` under ``folder`` (recursively, sorted by path) with its ``*_R.<ext>``: a
    folder of pairs or a TOD-layout folder (``texture_T_pose_P/NNNNNN_L.png``). TOD folders give
    their camera (data_params.pbtxt) and BOP ids (scene = sequence folder, image = frame number)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"folder: no such folder {folder}")
    lefts = sorted(p for p in folder.rglob("*_L.*") if p.suffix.lower() in IMAGE_EXT and p.is_file())
    if not lefts:
        raise ValueError(f"folder: no *_L.png (or .jpg) images under {folder}")
    pairs = []
    for p in lefts:
        r = p.with_name(p.name[: -len("_L" + p.suffix)] + "_R" + p.suffix)
        if not r.is_file():
            if need_right:
                raise ValueError(f"{r}: missing right image of {p}")
            r = None
        pairs.append((p, r))
    scenes: dict[Path, int] = {}
    for p, _ in pairs:
        scenes.setdefault(p.parent, len(scenes))

    def gen():
        for i, (lp, rp) in enumerate(pairs):
            rel = lp.relative_to(folder)
            stem = lp.name[: -len("_L" + lp.suffix)]
            name = "__".join(rel.parent.parts + (stem,)) if rel.parent.parts else stem
            im_id = int(stem) if stem.isdigit() else i
            yield Frame(i, name, read_rgb(lp), None if rp is None else read_rgb(rp), scenes[lp.parent], im_id,
                        (str(lp),) + (() if rp is None else (str(rp),)))
    return FrameSource(gen(), len(pairs), f"{len(pairs)} pairs in {folder}", camera=tod_camera(folder),
                       images=tuple(pairs))


@contextmanager
def _quiet_fd2():
    """File descriptor 2 sent to /dev/null: OpenCV's video backends print their own messages there (FFmpeg's
    "moov atom not found"), which our one-line errors say better. (Silences other threads' fd 2 meanwhile.)"""
    sys.stderr.flush()
    saved = os.dup(2)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(null)


def _open_video(path: Path):
    """``cv2.VideoCapture`` of ``path``, or ValueError naming it. OpenCV takes the name as a UTF-8 C string
    (and crashes on other bytes): such a path is opened through a temporary link with an ASCII name, removed
    again once the file is open."""
    import cv2
    name = str(path)
    try:
        name.encode("utf-8")
        link_dir = None
    except UnicodeEncodeError:
        link_dir = tempfile.mkdtemp(prefix="mvpvnet-video-")
        suffix = path.suffix if path.suffix.isascii() else ""
        name = os.path.join(link_dir, "video" + suffix)
        try:
            os.symlink(path.absolute(), name)
        except OSError as exc:
            shutil.rmtree(link_dir, ignore_errors=True)
            raise ValueError(f"{path}: OpenCV cannot open a video under this name, and a link to it failed "
                             f"({exc.strerror}); rename it to UTF-8") from None
    try:
        with _quiet_fd2():
            cap = cv2.VideoCapture(name)
            opened = cap.isOpened()
    finally:
        if link_dir is not None:
            shutil.rmtree(link_dir, ignore_errors=True)
    if not opened:
        raise ValueError(f"{path}: not a video OpenCV can read")
    return cap


def video_source(left, right=None, sbs: bool = False) -> FrameSource:
    """Two synchronised videos (left, right), or one side-by-side video (``sbs``: left half | right half)."""
    import cv2
    paths = [Path(left)] + ([] if right is None else [Path(right)])
    if sbs and right is not None:
        raise ValueError("right: give one side-by-side video with sbs=True, or two videos without it")
    if not sbs and right is None:
        raise ValueError("right: give the left and the right video, or one side-by-side video with sbs=True")
    for p in paths:
        if not p.is_file():
            raise ValueError(f"video: no such file {p}")
    caps = []
    try:
        for p in paths:
            caps.append(_open_video(p))
    except BaseException:
        for c in caps:
            c.release()
        raise
    counts = [int(c.get(cv2.CAP_PROP_FRAME_COUNT)) for c in caps]
    length = min(counts) if all(n > 0 for n in counts) else None

    def gen():
        try:
            i = 0
            while True:
                imgs = []
                for c in caps:
                    with _quiet_fd2():
                        ok, img = c.read()
                    if not ok:
                        return
                    imgs.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
                if sbs:
                    w = imgs[0].shape[1]
                    if w % 2:
                        raise ValueError(f"{paths[0]}: side-by-side frames must have an even width, got {w}")
                    imgs = [np.ascontiguousarray(imgs[0][:, : w // 2]), np.ascontiguousarray(imgs[0][:, w // 2:])]
                yield Frame(i, f"frame_{i:06d}", imgs[0], imgs[1], 0, i, tuple(str(p) for p in paths))
                i += 1
        finally:
            for c in caps:
                c.release()
    return FrameSource(gen(), length, f"video {', '.join(p.name for p in paths)}")


def open_source(*, left=None, right=None, pairs=None, video=None, sbs: bool = False, mono: bool = False) -> FrameSource:
    """The one source among ``left``/``right``, ``pairs`` and ``video`` (a path or [left, right])."""
    given = [n for n, v in (("left", left), ("pairs", pairs), ("video", video)) if v is not None]
    if len(given) != 1:
        raise ValueError("input: give exactly one of left/right, pairs or video"
                         + (f" (got {', '.join(given)})" if given else ""))
    if left is not None:
        if right is None and not mono:
            raise ValueError("right: a stereo mode needs the right image too (or mode='mono')")
        return pair_source(left, right)
    if right is not None:
        raise ValueError("right: goes with left")
    if pairs is not None:
        return folder_source(pairs, need_right=not mono)
    vids = [video] if isinstance(video, (str, Path)) else list(video)
    if not 1 <= len(vids) <= 2:
        raise ValueError(f"video: expected 1 (with sbs=True) or 2 videos, got {len(vids)}")
    return video_source(vids[0], vids[1] if len(vids) == 2 else None, sbs=sbs)



# ------------------------------------------------------------------------------------------ checks
def _size_mismatch(right, right_wh, left_wh) -> ValueError:
    return ValueError(f"{right}: right image is {right_wh[0]}x{right_wh[1]}, left {left_wh[0]}x{left_wh[1]}")


def check_frame(frame: Frame, views: int, mode: str) -> None:
    """A frame a run can use: with a right image when ``views`` is 2, of the left image's size."""
    if views == 2 and frame.right is None:
        raise ValueError(f"{frame.files[0] if frame.files else frame.name}: no right image for mode {mode!r}")
    if frame.right is not None and frame.right.shape != frame.left.shape:
        (h, w), (rh, rw) = frame.left.shape[:2], frame.right.shape[:2]
        raise _size_mismatch(frame.files[-1] if frame.files else frame.name, (rw, rh), (w, h))


def check_files(source: FrameSource) -> dict:
    """Every image file of ``source`` looked at before a run, as cheaply as its format allows
    (:func:`mvpvnet.io.images.image_size`): a file that is empty or holds no image, or a pair whose left and
    right sizes differ, raises ValueError naming the file. Returns the frame shapes (H, W, 3) found, in
    order of appearance, each with its first left image (a JPEG's size is known only once it is decoded)."""
    shapes: dict = {}
    for left, right in source.images:
        sizes = [image_size(p) for p in (left, right) if p is not None]
        if len(sizes) == 2 and None not in sizes and sizes[0] != sizes[1]:
            raise _size_mismatch(right, sizes[1], sizes[0])
        if sizes[0] is not None:
            shapes.setdefault((sizes[0][1], sizes[0][0], 3), left)
    return shapes
