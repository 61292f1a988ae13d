"""Training augmentation of thesis §4.3 / design.md, applied consistently to images, masks and keypoints.

Every function is pure given its random draws: :func:`sample_params` draws one
:class:`AugmentParams` from a ``numpy.random.Generator``; :func:`apply_augmentation` applies it.

Stereo consistency: a pair (V = 2) gets ONE geometric transform, a scaling about the principal
point, which keeps a rectified rig rectified (rows stay rows; it is a change of focal length). A
rotation about the optical axis would tilt the epipolar lines, so it is only drawn when
``allow_rotation`` (mono / parallel training, V = 1). Background replacement uses the same background
image for both views, the right one shifted left by a random disparity, as a plane behind the object
would appear. Colour jitter and blur are drawn once and applied to every view.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple, Sequence

import cv2
import numpy as np

from ..io.images import imread

__all__ = ["AugmentParams", "AugmentedViews", "sample_params", "draw_coarse", "apply_augmentation", "similarity_matrix",
           "warp_views", "color_jitter", "gaussian_blur", "replace_background", "procedural_background",
           "BackgroundBank", "Augmenter", "object_crop", "random_window"]

_IMAGE_EXT = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


class AugmentParams(NamedTuple):
    """One draw of augmentation parameters (shared by all views of a sample)."""
    scale: float              # image scale about ``center_px``
    angle_deg: float          # rotation about the optical axis (counter-clockwise in the image)
    brightness: float         # multiplicative factors (1 = unchanged)
    contrast: float
    saturation: float
    hue: float                # hue shift, fraction of the colour circle
    blur_sigma_px: float      # 0 = no blur
    background: int           # index into the background bank, -1 = keep the original background
    background_shift_px: float  # disparity of the background plane between left and right


class AugmentedViews(NamedTuple):
    """images (V,H,W,3) uint8, masks (V,H,W) bool, keypoints_px (V,K,2) float64."""
    images: np.ndarray
    masks: np.ndarray
    keypoints_px: np.ndarray


def similarity_matrix(scale: float, angle_deg: float, center_px: Sequence[float]) -> np.ndarray:
    """(2,3) affine map x' = s R(angle) (x - c) + c in pixels (angle counter-clockwise on screen)."""
    return cv2.getRotationMatrix2D((float(center_px[0]), float(center_px[1])), float(angle_deg), float(scale))


def warp_views(images: np.ndarray, masks: np.ndarray, keypoints_px: np.ndarray, A: np.ndarray) -> AugmentedViews:
    """Apply one (2,3) affine map to every view: bilinear for images, nearest for masks, exact for points.

    images (V,H,W,3) uint8, masks (V,H,W) bool, keypoints_px (V,K,2). Pixels mapped from outside the
    image replicate the border (no object there: masks get 0).
    """
    images, masks, keypoints_px = _check_views(images, masks, keypoints_px)
    A = np.asarray(A, dtype=np.float64)
    if A.shape != (2, 3):
        raise ValueError(f"A must be (2,3), got {A.shape}")
    V, H, W = masks.shape
    out_img = np.empty_like(images)
    out_mask = np.empty_like(masks)
    for v in range(V):
        out_img[v] = cv2.warpAffine(images[v], A, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        out_mask[v] = cv2.warpAffine(masks[v].astype(np.uint8), A, (W, H), flags=cv2.INTER_NEAREST,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
    kp = keypoints_px @ A[:, :2].T + A[:, 2]
    return AugmentedViews(out_img, out_mask, kp)


def color_jitter(image: np.ndarray, brightness: float = 1.0, contrast: float = 1.0, saturation: float = 1.0,
                 hue: float = 0.0) -> np.ndarray:
    """Brightness, contrast, saturation factors and a hue shift (fraction of the circle) on (H,W,3) uint8 RGB."""
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be (H,W,3) uint8, got {image.shape} {image.dtype}")
    x = image.astype(np.float32) * brightness
    gray_mean = (x @ np.array([0.299, 0.587, 0.114], np.float32)).mean()
    x = (x - gray_mean) * contrast + gray_mean
    gray = (x @ np.array([0.299, 0.587, 0.114], np.float32))[..., None]
    x = (x - gray) * saturation + gray
    x = np.clip(x, 0, 255).astype(np.uint8)
    if hue != 0.0:
        hsv = cv2.cvtColor(x, cv2.COLOR_RGB2HSV_FULL)  # H in 0..255 covers the full circle
        hsv[..., 0] = (hsv[..., 0].astype(np.int32) + int(round(hue * 256))) % 256
        x = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB_FULL)
    return x


def gaussian_blur(image: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian blur with standard deviation ``sigma_px`` (0 = identity) of an (H,W,3) uint8 image."""
    if sigma_px <= 0:
        return image
    return cv2.GaussianBlur(image, (0, 0), sigmaX=float(sigma_px), borderType=cv2.BORDER_REFLECT)


def replace_background(image: np.ndarray, mask: np.ndarray, background: np.ndarray, feather_px: float = 1.0) -> np.ndarray:
    """Pixels outside ``mask`` take ``background`` (same size); a thin feather hides the cut edge."""
    if background.shape != image.shape:
        raise ValueError(f"background must match the image shape {image.shape}, got {background.shape}")
    alpha = mask.astype(np.float32)
    if feather_px > 0:
        alpha = cv2.GaussianBlur(alpha, (0, 0), feather_px)
        alpha = np.maximum(alpha, mask.astype(np.float32))  # the object itself stays untouched
    alpha = alpha[..., None]
    return (image.astype(np.float32) * alpha + background.astype(np.float32) * (1 - alpha)).round().astype(np.uint8)


def procedural_background(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A random (H,W,3) uint8 background: smooth multi-scale colour noise, gradients, blobs and strokes.

    Deliberately unlike TOD's printed textures (no regular tiling, soft natural-looking clutter).
    """
    h, w = int(height), int(width)
    img = np.zeros((h, w, 3), np.float32)
    for octave in range(4):  # value noise at several scales
        cells = 2 ** (octave + 1)
        small = rng.random((cells + 1, cells + 1, 3)).astype(np.float32)
        img += cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC) / (2 ** octave)
    img = (img - img.min()) / max(float(np.ptp(img)), 1e-6) * 255.0
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    theta = rng.uniform(0, 2 * math.pi)
    ramp = (np.cos(theta) * xx / w + np.sin(theta) * yy / h)
    img += (ramp[..., None] * rng.uniform(-80, 80, 3)).astype(np.float32)
    out = np.clip(img, 0, 255).astype(np.uint8)
    for _ in range(int(rng.integers(3, 12))):
        color = tuple(int(c) for c in rng.integers(0, 256, 3))
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        if rng.random() < 0.5:
            axes = (int(rng.integers(3, max(4, w // 4))), int(rng.integers(3, max(4, h // 4))))
            cv2.ellipse(out, c, axes, float(rng.uniform(0, 180)), 0, 360, color, -1, cv2.LINE_AA)
        else:
            e = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            cv2.line(out, c, e, color, int(rng.integers(1, max(2, min(h, w) // 30))), cv2.LINE_AA)
    return cv2.GaussianBlur(out, (0, 0), 0.7)


class BackgroundBank:
    """Source of background images: a folder the user names, or by default procedural patterns plus
    the natural photographs that ship inside scikit-image (when it is installed).

    ``get(index, rng, height, width)`` returns an (H, W + extra, 3) uint8 crop, resized to cover.
    """

    def __init__(self, folder: str | Path | None = None, procedural_count: int = 64, seed: int = 0):
        self.images: list[np.ndarray] = []
        self.procedural_count = 0
        self._seed = int(seed)
        self._procedural: dict = {}  # (index, h, w) -> image, generated once
        if folder is not None:
            folder = Path(folder)
            if not folder.is_dir():
                raise ValueError(f"augment.background_dir: not a folder: {folder}")
            files = sorted(p for p in folder.rglob("*") if p.suffix.lower() in _IMAGE_EXT)
            for p in files:
                try:
                    bgr = imread(p, cv2.IMREAD_COLOR)
                except OSError:  # unreadable (permissions): not a background
                    bgr = None
                if bgr is not None:
                    self.images.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
            if not self.images:
                raise ValueError(f"augment.background_dir: no readable images in {folder}")
        else:
            self.images.extend(_skimage_photos())
            self.procedural_count = int(procedural_count)

    def __len__(self) -> int:
        return len(self.images) + self.procedural_count

    def get(self, index: int, rng: np.random.Generator, height: int, width: int) -> np.ndarray:
        if not 0 <= index < len(self):
            raise ValueError(f"index must be in [0, {len(self)}), got {index}")
        if index >= len(self.images):
            # procedural images are generated on demand from their own seed: same index, same image
            key = (index, height, width)
            if key not in self._procedural:
                if len(self._procedural) >= 256:  # stereo shifts vary the width: keep memory bounded
                    self._procedural.clear()
                g = np.random.default_rng((self._seed, index))
                self._procedural[key] = procedural_background(g, height, width)
            return self._procedural[key]
        src = self.images[index]
        sh, sw = src.shape[:2]
        zoom = max(height / sh, width / sw) * rng.uniform(1.0, 1.6)
        resized = cv2.resize(src, (max(width, int(math.ceil(sw * zoom))), max(height, int(math.ceil(sh * zoom)))),
                             interpolation=cv2.INTER_AREA if zoom < 1 else cv2.INTER_LINEAR)
        y0 = int(rng.integers(0, resized.shape[0] - height + 1))
        x0 = int(rng.integers(0, resized.shape[1] - width + 1))
        crop = resized[y0:y0 + height, x0:x0 + width]
        if rng.random() < 0.5:
            crop = crop[:, ::-1]
        return np.ascontiguousarray(crop)


def _skimage_photos() -> list[np.ndarray]:
    try:
        import skimage.data as skd
    except ImportError:
        return []
    photos = []
    for name in ("astronaut", "coffee", "chelsea", "rocket", "hubble_deep_field", "immunohistochemistry",
                 "retina", "colorwheel"):
        try:
            img = getattr(skd, name)()
        except (AttributeError, OSError, ValueError, ImportError):
            continue
        if img.ndim == 3 and img.shape[2] >= 3:
            photos.append(np.ascontiguousarray(img[..., :3]).astype(np.uint8))
    return photos


def sample_params(rng: np.random.Generator, cfg: dict, *, allow_rotation: bool, num_backgrounds: int,
                  max_background_shift_px: float = 0.0, coarse: bool = False) -> AugmentParams:
    """Draw one AugmentParams from the ``augment`` config section (see mvpvnet.config.SCHEMA); ``coarse``: a
    sample of the coarse pass, its scale times ``coarse_scale`` (:func:`draw_coarse`)."""
    if not cfg.get("enabled", True):
        return AugmentParams(1.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, -1, 0.0)
    lo, hi = cfg["scale_range"]
    scale = float(rng.uniform(lo, hi)) * (cfg["coarse_scale"] if coarse else 1.0)
    angle = float(rng.uniform(-cfg["rotation_deg"], cfg["rotation_deg"])) if allow_rotation else 0.0
    jit = lambda a: float(rng.uniform(1 - a, 1 + a))  # noqa: E731
    brightness, contrast, saturation = jit(cfg["brightness"]), jit(cfg["contrast"]), jit(cfg["saturation"])
    hue = float(rng.uniform(-cfg["hue"], cfg["hue"]))
    blur = float(rng.uniform(*cfg["blur_sigma_px"])) if rng.random() < cfg["blur_p"] else 0.0
    use_bg = num_backgrounds > 0 and rng.random() < cfg["background_p"]
    bg = int(rng.integers(0, num_backgrounds)) if use_bg else -1
    shift = float(rng.uniform(0.0, max_background_shift_px)) if use_bg else 0.0
    return AugmentParams(scale, angle, brightness, contrast, saturation, hue, blur, bg, shift)


def draw_coarse(rng: np.random.Generator, cfg: dict) -> bool:
    """Whether a sample is one of the coarse pass's (``augment.coarse_p``); no draw when that is 0, so the random
    stream of a config without coarse samples is what it always was."""
    p = cfg.get("coarse_p", 0.0) if cfg.get("enabled", True) else 0.0
    return p > 0 and bool(rng.random() < p)


def apply_augmentation(images: np.ndarray, masks: np.ndarray, keypoints_px: np.ndarray, params: AugmentParams,
                       *, center_px: Sequence[float] | None = None, backgrounds: BackgroundBank | None = None,
                       rng: np.random.Generator | None = None) -> AugmentedViews:
    """Apply ``params`` to V views: background, then scale/rotation about ``center_px``, colour, blur.

    images (V,H,W,3) uint8 RGB, masks (V,H,W) bool, keypoints_px (V,K,2). View 0 is the left camera;
    view 1 (if any) the right one of a rectified rig. ``center_px`` defaults to the image centre; pass the
    principal point (cx, cy) to keep intrinsics-consistent scaling.
    """
    images, masks, keypoints_px = _check_views(images, masks, keypoints_px)
    V, H, W = masks.shape
    images = images.copy()
    if params.background >= 0:
        if backgrounds is None or rng is None:
            raise ValueError("backgrounds and rng are needed when params.background >= 0")
        shift = int(round(params.background_shift_px))
        bg = backgrounds.get(params.background, rng, H, W + shift)
        for v in range(V):
            # right camera sees the plane shifted left by its disparity: crop further right in the wide image
            x0 = shift if v == 1 else 0
            crop = np.ascontiguousarray(bg[:, x0:x0 + W])
            images[v] = replace_background(images[v], masks[v], crop)
    if params.scale != 1.0 or params.angle_deg != 0.0:
        c = (W / 2.0, H / 2.0) if center_px is None else center_px
        images, masks, keypoints_px = warp_views(images, masks, keypoints_px,
                                                 similarity_matrix(params.scale, params.angle_deg, c))
    for v in range(V):
        img = color_jitter(images[v], params.brightness, params.contrast, params.saturation, params.hue)
        images[v] = gaussian_blur(img, params.blur_sigma_px)
    return AugmentedViews(images, masks, np.asarray(keypoints_px, np.float64))


def object_crop(images: np.ndarray, masks: np.ndarray, keypoints_px: np.ndarray, crop_hw: Sequence[int],
                rng: np.random.Generator, position: Sequence[float] = (0.1, 0.9)) -> AugmentedViews:
    """Random (h, w) window, the same for every view, around the views' objects.

    ``position``: the range of an object centre's relative place in the window along each axis. With one
    view its centre lies uniformly in that range. With several (a rectified pair) the rows hold the mean
    centre in the range, and the column is uniform over every window that holds at least one view's
    centre in it, so each view's object can sit anywhere in the window (or outside it) and the network
    learns no place for it. One window for all views keeps the rig's geometry: the same rows and the true
    disparity, which a network on the stacked pair meets at test time (a window per view would teach it
    disparities near zero; a window that always holds both objects, that the left one sits right of the
    middle). Windows reaching past the image are padded by edge replication (masks with 0). Keypoints
    move with the window.
    """
    images, masks, keypoints_px = _check_views(images, masks, keypoints_px)
    V, H, W = masks.shape
    h, w = int(crop_hw[0]), int(crop_hw[1])
    centres = []
    for v in range(V):
        ys, xs = np.nonzero(masks[v])
        centres.append((xs.mean(), ys.mean()) if len(xs) else (W / 2.0, H / 2.0))
    lo, hi = float(position[0]), float(position[1])
    xs_c, ys_c = [c[0] for c in centres], [c[1] for c in centres]
    y0 = int(round(np.mean(ys_c) - rng.uniform(lo, hi) * h))
    # the leftmost centre at u*w, u uniform over the windows that hold at least one centre in [lo*w, hi*w]
    span = (max(xs_c) - min(xs_c)) / w
    x0 = int(round(min(xs_c) - rng.uniform(lo - span, hi) * w))
    return _cut_window(images, masks, keypoints_px, x0, y0, h, w)


def random_window(images: np.ndarray, masks: np.ndarray, keypoints_px: np.ndarray, crop_hw: Sequence[int],
                  rng: np.random.Generator) -> AugmentedViews:
    """A uniformly placed (h, w) window, the same for every view (edge-replicated where it overhangs)."""
    images, masks, keypoints_px = _check_views(images, masks, keypoints_px)
    _, H, W = masks.shape
    h, w = int(crop_hw[0]), int(crop_hw[1])
    y0 = int(rng.integers(min(0, H - h), max(0, H - h) + 1))
    x0 = int(rng.integers(min(0, W - w), max(0, W - w) + 1))
    return _cut_window(images, masks, keypoints_px, x0, y0, h, w)


def _cut_window(images, masks, keypoints_px, x0: int, y0: int, h: int, w: int) -> AugmentedViews:
    """The (h, w) window at column x0, row y0 of every view; edge-replicated where it overhangs."""
    A = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0]])
    out_i = np.stack([cv2.warpAffine(img, A, (w, h), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
                      for img in images])
    out_m = np.stack([cv2.warpAffine(m.astype(np.uint8), A, (w, h), flags=cv2.INTER_NEAREST,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0 for m in masks])
    return AugmentedViews(out_i, out_m, keypoints_px - np.array([x0, y0], np.float64))


class Augmenter:
    """Callable bundle of the config section, the background bank and the rotation rule.

    ``Augmenter(cfg_augment, allow_rotation=True)(images, masks, keypoints_px, rng, center_px=None)``.
    """

    negative_crop_p = 0.3  # share of training crops drawn anywhere in the image (only with crop_px)

    def __init__(self, cfg: dict, *, allow_rotation: bool, seed: int = 0):
        self.cfg = dict(cfg)
        self.allow_rotation = bool(allow_rotation)
        self.backgrounds = BackgroundBank(cfg.get("background_dir"), seed=seed) if cfg.get("enabled", True) \
            and cfg.get("background_p", 0) > 0 else None

    def __call__(self, images, masks, keypoints_px, rng: np.random.Generator, center_px=None,
                 max_background_shift_px: float = 0.0) -> AugmentedViews:
        n_bg = 0 if self.backgrounds is None else len(self.backgrounds)
        crop = self.cfg.get("crop_px")
        coarse = draw_coarse(rng, self.cfg)
        if crop is not None:
            # cut a window 1.6x the crop first, so the rest of the work is on few pixels: around the object,
            # or (with p = negative_crop_p) anywhere, which teaches the network what is not the object; a coarse
            # sample's window is larger by 1 / coarse_scale, so that once shrunk it still fills the crop
            grow = 1.6 / (self.cfg["coarse_scale"] if coarse else 1.0)
            pre = (int(math.ceil(grow * crop[0])), int(math.ceil(grow * crop[1])))
            if rng.random() < self.negative_crop_p:
                images, masks, keypoints_px = random_window(images, masks, keypoints_px, pre, rng)
            else:
                images, masks, keypoints_px = object_crop(images, masks, keypoints_px, pre, rng, (0.5, 0.5))
            center_px = ((pre[1] - 1) / 2.0, (pre[0] - 1) / 2.0)
        params = sample_params(rng, self.cfg, allow_rotation=self.allow_rotation, num_backgrounds=n_bg,
                               max_background_shift_px=max_background_shift_px, coarse=coarse)
        out = apply_augmentation(images, masks, keypoints_px, params, center_px=center_px,
                                 backgrounds=self.backgrounds, rng=rng)
        if crop is not None:
            out = object_crop(out.images, out.masks, out.keypoints_px, crop, rng)
        return out


def _check_views(images, masks, keypoints_px):
    images = np.asarray(images)
    masks = np.asarray(masks)
    keypoints_px = np.asarray(keypoints_px, dtype=np.float64)
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise ValueError(f"images must be (V,H,W,3) uint8, got {images.shape} {images.dtype}")
    if masks.shape != images.shape[:3]:
        raise ValueError(f"masks must be (V,H,W) = {images.shape[:3]}, got {masks.shape}")
    if keypoints_px.ndim != 3 or keypoints_px.shape[0] != images.shape[0] or keypoints_px.shape[2] != 2:
        raise ValueError(f"keypoints_px must be (V,K,2) with V = {images.shape[0]}, got {keypoints_px.shape}")
    return images, masks.astype(bool), keypoints_px
