"""Output records of :func:`mvpvnet.predict.folder.predict_folder`: the poses.jsonl object and poses.csv row
of a frame, the overlay pictures, and the output folder (outputs appear there only when a run is complete;
what a previous run wrote is then replaced)."""
from __future__ import annotations

import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..io.files import process_running
from .sources import Frame

if TYPE_CHECKING:
    from .input_geometry import InputGeometry

__all__ = ["OUTPUT_FILES", "json_clean", "frame_record", "CSV_HEADER", "csv_row", "model_box_corners", "draw_frame",
           "StagedOutputs", "check_out_dir"]

# run.json last: it is moved into place after the others, so a run.json says the outputs beside it are complete
OUTPUT_FILES = ("poses.jsonl", "poses.csv", "bop_results.csv", "overlays", "run.json")
STAGING_PREFIX = ".mvpvnet-predict-"  # + pid: the hidden folder in out_dir a run writes into


# ------------------------------------------------------------------------------------------ records
def json_clean(v):
    """``v`` with non-finite floats replaced by None (inside lists and dicts), for JSON."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, list):
        return [json_clean(x) for x in v]
    if isinstance(v, dict):
        return {k: json_clean(x) for k, x in v.items()}
    return v


def frame_record(frame: Frame, p, geom: InputGeometry, extra_ms: dict) -> dict:
    """The poses.jsonl object of one frame.

    Keys: index, name, files, valid, reason (None when valid), R (3x3), t (m) in the left camera
    (raw when calibrated), R_rectified / t_rectified, keypoints_px (V,K,2) and keypoint_cov_px2
    (V,K,2,2) in the rectified images' pixels, keypoint_valid (V,K), view_scores (V), views_used (V), view_errors (V: why a view was left out),
    rms_px (the solver's reprojection RMS), pose_cov / pose_cov_rectified (6x6, the pose covariance of
    ``PosePrediction.pose_cov``: rotation error in rad, then translation in m, in the frame of R, t / of
    R_rectified, t_rectified; None where the solver gives none), timings_ms (read, rectify, network,
    priors, voting, pnp, total).
    """
    sx, sy = geom.rescale.factors
    kp = geom.rescale.stored_px(p.keypoints_px)
    D = np.diag([1.0 / sx, 1.0 / sy])
    cov = D @ np.asarray(p.keypoint_cov_px2, np.float64) @ D
    R_rect, t_rect = np.asarray(p.R, np.float64), np.asarray(p.t, np.float64).reshape(3)
    R, t = geom.R_cam_rect @ R_rect, geom.R_cam_rect @ t_rect
    cov_rect = cov_raw = None
    if p.pose_cov is not None and np.all(np.isfinite(p.pose_cov)):
        cov_rect = np.asarray(p.pose_cov, np.float64)
        B = np.kron(np.eye(2), geom.R_cam_rect)  # both error vectors turn with the frame
        cov_raw = B @ cov_rect @ B.T
    timings = dict(extra_ms)
    timings.update({k: float(v) for k, v in p.timings_ms.items() if k != "total"})
    timings["total"] = float(p.timings_ms.get("total", 0.0)) + sum(extra_ms.values())
    rec = {
        "index": frame.index, "name": frame.name, "files": list(frame.files),
        "valid": bool(p.valid), "reason": None if p.valid else (p.error or "invalid"),
        "R": R.tolist(), "t": t.tolist(), "R_rectified": R_rect.tolist(), "t_rectified": t_rect.tolist(),
        "keypoints_px": kp.tolist(), "keypoint_cov_px2": cov.tolist(),
        "keypoint_valid": np.asarray(p.keypoint_valid, bool).tolist(),
        "view_scores": np.asarray(p.view_scores, np.float64).tolist(),
        "views_used": np.asarray(p.views_used, bool).tolist(),
        "view_errors": list(getattr(p, "view_errors", None) or [None] * len(p.views_used)),
        "rms_px": np.asarray(p.pnp.rms_px, np.float64).tolist() if getattr(p.pnp, "rms_px", None) is not None
        else None,
        "pose_cov": None if cov_raw is None else cov_raw.tolist(),
        "pose_cov_rectified": None if cov_rect is None else cov_rect.tolist(),
        "timings_ms": timings,
    }
    return json_clean(rec)


CSV_HEADER = (["index", "name", "valid", "reason"] + [f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)]
               + ["tx_m", "ty_m", "tz_m", "views_used", "total_ms"])


def csv_row(rec: dict) -> list:
    R = np.asarray([[np.nan if x is None else x for x in row] for row in rec["R"]], np.float64).reshape(9)
    t = np.asarray([np.nan if x is None else x for x in rec["t"]], np.float64)
    fmt = lambda x: "" if not np.isfinite(x) else repr(float(x))  # noqa: E731
    return ([rec["index"], rec["name"], int(rec["valid"]), rec["reason"] or ""] + [fmt(x) for x in R]
            + [fmt(x) for x in t] + ["".join("1" if u else "0" for u in rec["views_used"]),
                                     f"{rec['timings_ms']['total']:.2f}"])



# ------------------------------------------------------------------------------------------ overlays
def model_box_corners(meta: dict, model_path=None) -> np.ndarray:
    from ..viz import box_corners
    candidates = [Path(model_path)] if model_path else []
    cfg = meta.get("config") or {}
    root, obj = (cfg.get("data") or {}).get("root"), meta.get("object_name")
    if not model_path and root and obj:
        candidates.append(Path(root) / "objects" / f"{obj}.obj")
    for c in candidates:
        if c.is_file():
            from ..data.tod_labels import read_tod_model
            return box_corners(read_tod_model(c).vertices)
        if model_path:
            raise ValueError(f"model_path: no such file {c}")
    return box_corners(np.asarray(meta["keypoints_3d"], np.float64))


def draw_frame(images, rec: dict, p, geom: InputGeometry, corners: np.ndarray, mode: str) -> list[np.ndarray]:
    """Overlay pictures (RGB) of one frame: the predicted masks, the 3D box of a valid pose and the
    voted keypoints, on the rectified images (one per view)."""
    import cv2
    from ..viz import MASK_RGB, MONO_RGB, MULTI_RGB, draw_box, draw_crosses, overlay_mask
    colour = MONO_RGB if mode == "mono" else MULTI_RGB
    R_rect = np.asarray(rec["R_rectified"], np.float64) if rec["valid"] else None
    t_rect = np.asarray(rec["t_rectified"], np.float64) if rec["valid"] else None
    out = []
    for v, img in enumerate(images):
        if img is None:
            continue
        pic = np.ascontiguousarray(img.copy())
        if p.masks is not None and v < len(p.masks):
            pic = overlay_mask(pic, geom.rescale.stored_mask(np.asarray(p.masks[v])), MASK_RGB)
        if R_rect is not None:
            T = geom.T_right if v == 1 else np.eye(4)
            draw_box(pic, corners, geom.K_native, T[:3, :3] @ R_rect, T[:3, :3] @ t_rect + T[:3, 3], colour)
        kp = np.asarray([[np.nan if x is None else x for x in uv] for uv in rec["keypoints_px"][v]], np.float64)
        kv = np.asarray(rec["keypoint_valid"][v], bool)
        draw_crosses(pic, kp[kv], colour)
        text = mode if rec["valid"] else f"invalid: {rec['reason']}"
        scale = max(0.35, pic.shape[0] / 720)
        cv2.putText(pic, text[:80], (6, int(18 * scale) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale,
                    colour if rec["valid"] else (255, 60, 60), 1, cv2.LINE_AA)
        out.append(pic)
    return out


# ------------------------------------------------------------------------------------------ output folder
class StagedOutputs:
    """The outputs of one run, written into a hidden folder inside ``out_dir`` (:meth:`path`) and moved into
    place by :meth:`commit` when the run is complete. Leaving the ``with`` block by an error (or Ctrl-C)
    removes them: ``out_dir`` stays as it was, a folder the run created is removed again.

    ``out_dir`` must be new or empty unless ``overwrite``; then the commit replaces what a previous run
    wrote there (``OUTPUT_FILES``) and nothing else. Staging folders of runs that were killed are removed."""

    def __init__(self, out_dir: Path, overwrite: bool):
        out_dir = Path(out_dir)
        check_out_dir(out_dir, overwrite)
        if out_dir.is_dir():
            _remove_stale_staging(out_dir)
        self.out_dir = out_dir
        self.created = [p for p in (out_dir, *out_dir.parents) if not p.exists()]  # deepest first
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
            self.dir = Path(tempfile.mkdtemp(prefix=f"{STAGING_PREFIX}{os.getpid()}-", dir=out_dir))
        except OSError as exc:
            self._remove_created()
            raise OSError(exc.errno, f"out_dir: cannot write into {out_dir} ({exc.strerror})") from None

    def path(self, name: str) -> Path:
        return self.dir / name

    def commit(self) -> None:
        """Move the outputs into ``out_dir``, run.json last; the previous run's go to the staging folder,
        which is then removed. A rename that fails puts everything back as it was."""
        old = self.dir / "previous"
        old.mkdir()
        moved = []  # (from, to) in order, to undo
        try:
            for name in sorted(OUTPUT_FILES, key=lambda n: n != "run.json"):  # no stale run.json meanwhile
                if (self.out_dir / name).exists():
                    os.replace(self.out_dir / name, old / name)
                    moved.append((self.out_dir / name, old / name))
            for name in OUTPUT_FILES:
                if (self.dir / name).exists():
                    os.replace(self.dir / name, self.out_dir / name)
                    moved.append((self.dir / name, self.out_dir / name))
        except BaseException:
            for src, dst in reversed(moved):
                os.replace(dst, src)
            raise
        shutil.rmtree(self.dir, ignore_errors=True)

    def discard(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)
        self._remove_created()

    def _remove_created(self) -> None:
        for d in self.created:
            try:
                d.rmdir()
            except OSError:
                break

    def __enter__(self) -> "StagedOutputs":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.discard()


def check_out_dir(out_dir: Path, overwrite: bool) -> None:
    """``out_dir`` can take a run's outputs: new, empty, or (``overwrite``) any folder."""
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"out_dir: {out_dir} exists and is not a folder")
    if not overwrite and out_dir.is_dir() and any(not p.name.startswith(STAGING_PREFIX) for p in out_dir.iterdir()):
        raise ValueError(f"out_dir: {out_dir} exists and is not empty; pass overwrite=True to replace its poses")


def _remove_stale_staging(out_dir: Path) -> None:
    """Remove the staging folders in ``out_dir`` of runs whose process is gone (killed mid-run)."""
    for p in out_dir.glob(STAGING_PREFIX + "*"):
        pid = p.name[len(STAGING_PREFIX):].split("-")[0]
        if pid.isdigit() and int(pid) != os.getpid() and not process_running(int(pid)):
            shutil.rmtree(p, ignore_errors=True)
