"""Frame sources of :func:`mvpvnet.predict.folder.predict_folder`: one image pair, a folder of pairs (or a
TOD-layout folder, whose data_params.pbtxt gives the camera), or stereo / side-by-side videos."""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from ..io.images import imread

__all__ = ["Frame", "FrameSource", "read_rgb", "pair_source", "tod_camera", "folder_source", "video_source",
           "open_source", "IMAGE_EXT"]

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
    return FrameSource(gen(), 1, f"pair {left.name}")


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
    return FrameSource(gen(), len(pairs), f"{len(pairs)} pairs in {folder}", camera=tod_camera(folder))


def video_source(left, right=None, sbs: bool = False) -> FrameSource:
    """Two synchronised videos (left, right), or one side-by-side video (``sbs``: left half | right half)."""
    import cv2
    paths = [Path(left)] + ([] if right is None else [Path(right)])
    if sbs and right is not None:
        raise ValueError("right: give one side-by-side video with sbs=True, or two videos without it")
    if not sbs and right is None:
        raise ValueError("right: give the left and the right video, or one side-by-side video with sbs=True")
    caps = []
    for p in paths:
        if not p.is_file():
            raise ValueError(f"video: no such file {p}")
        cap = cv2.VideoCapture(str(p))
        if not cap.isOpened():
            raise ValueError(f"{p}: not a video OpenCV can read")
        caps.append(cap)
    counts = [int(c.get(cv2.CAP_PROP_FRAME_COUNT)) for c in caps]
    length = min(counts) if all(n > 0 for n in counts) else None

    def gen():
        try:
            i = 0
            while True:
                imgs = []
                for c in caps:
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

