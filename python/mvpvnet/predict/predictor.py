"""End-to-end pose prediction: PVNet -> single-object priors -> RANSAC voting -> multi-view PnP.

Systems (docs/conventions.md): ``mode="mono"`` runs a views=1 net on the left image and solves PnP on one
view; ``"parallel"`` runs the same views=1 net on left and right (one batched forward) -- or on every
camera of a calibrated rig of V >= 2 cameras (``T_cam_ref``); ``"stereo"`` runs a views=2 net on the
stacked pair. The multi-view modes then solve the covariance-weighted joint PnP with lowest-variance
initialisation and view rejection (the worst view against the best of all views).
"""
from __future__ import annotations

import math
import time

import numpy as np
import torch

from .. import checkpoint as ckpt
from ..devices import check_device
from ..geometry import stereo_right_transform
from ..nets.pvnet import PVNet, PVNetOutput
from ..voting.options import OPTIONS as VOTING_OPTIONS, check_options, integer
from ..voting.priors import enforce_detection, unimodal_mask
from ..systems import SYSTEMS, default_system, image_views, network_views
from .checks import (as_image_batch, check_depth_range, check_hull_points, check_image_size, check_keypoints_3d,
                     check_priors, check_rig, check_size)
from .confidence import FrameCalibration, apply_calibration, frame_features
from .frame_pose import FrameSetup, PosePrediction, solve_frame
from .export import RUNTIMES, onnxruntime_network
from .windows import check_two_stage, located_groups, network_groups
from ..nets.locator import Locator
from .validity import CHI2_QUANTILE, DEPTH_MARGIN, MAX_MASK_FRACTION, MIN_INLIER_RATIO, ValidityRule
from ..voting.ransac import ransac_voting

__all__ = ["Predictor", "MODES"]

MODES = SYSTEMS  # Predictor(mode=...) takes the systems of mvpvnet.systems (the config's `system`)

class Predictor:
    """Pose from RGB (pairs) with a trained PVNet (see module docstring).

    Args:
        net: ``PVNet``; views=1 for "mono"/"parallel", views=2 for "stereo".
        keypoints_3d: (K, 3) model keypoints, m, in the net's keypoint order.
        K: (3, 3) intrinsics of the images given to ``predict`` (shared by both rectified views), or a
            sequence of one (3, 3) per view.
        baseline: stereo baseline, m (> 0; ignored in "mono", may be None there, and where ``T_cam_ref``
            is given).
        mode: "mono", "parallel" or "stereo".
        T_cam_ref: "parallel" with any calibrated rig: a sequence of V >= 2 (4, 4) transforms camera_v <-
            reference camera (the first, whose frame R, t are in, is normally the identity); K is then
            (3, 3) shared or (V, 3, 3). "stereo" takes only the transform of the right camera of a
            horizontal pair ([I, T_right]). None: the rectified pair ``[I, right of baseline]``.
        priors: True (both single-object priors), False (none), or a collection of names from
            ``PRIORS`` ("detection", "unimodal").
        device: where the network and voting run (default: the net's device).
        voting_kwargs: extra keyword arguments of ``ransac_voting`` (``seed`` defaults to 0, so
            predictions are reproducible; ``backend`` defaults to "auto": the voting, and the unimodal
            prior's voting, run in the extension's CPU kernels on the CPU and in PyTorch elsewhere).
        pnp_kwargs: extra keyword arguments of ``mvpvnet.pnp.api.solve_multiview_pnp`` (defaults:
            weighting="mahalanobis", init="lowest_variance", reject_ratio=10.0; docs/inference.md says why).
        min_mask_pixels: N_min of the detection prior (the smallest training mask).
        detection_step: probability step of the detection prior.
        unimodal_kwargs: extra keyword arguments of ``unimodal_mask`` (bin_px, ratio, ...).
        cov_floor_px2: added to each covariance's diagonal: ideal votes give singular covariances that
            the whitened PnP cannot invert.
        autocast_dtype: e.g. ``torch.bfloat16`` to run the network under autocast (None: float32).
        min_inlier_ratio: least mean RANSAC inlier ratio over a used view's valid keypoints
            (``MIN_INLIER_RATIO``).
        max_mask_fraction: largest share of the image a used view's mask may cover
            (``MAX_MASK_FRACTION``).
        chi2_quantile: quantile of the reprojection test (``CHI2_QUANTILE``); None switches the test off.
        keypoint_cov_scale: factor on every keypoint covariance (floor included): the voting covariance
            of a trained network is over-confident by a factor its validation frames measure
            (``mvpvnet.eval.calibration``; stored in training checkpoints, read by ``from_checkpoint``).
            It weighs no view against another, so the pose is unchanged; the reprojection test and
            ``pose_cov`` use the calibrated covariances.
        depth_range_m: (near, far) m, the depths of the object the network was trained at (scale augmentation
            included; stored in training checkpoints, read by ``from_checkpoint``): a pose outside them by more
            than ``DEPTH_MARGIN`` is not valid. None: not tested.
        hull_points_3d: (M, 3) m, the model's outline points (``mvpvnet.keypoints.hull_points``; stored in
            training checkpoints): a view whose mask overlaps the model's outline at the pose by an IoU below
            ``MIN_SILHOUETTE_IOU`` is not valid. None: not tested.
        calibration: a ``FrameCalibration`` of this system (or its dict form), fitted on frames with known poses
            the network was not trained on (``mvpvnet-calibrate``; stored in checkpoints per system, read by
            ``from_checkpoint``): it sets ``PosePrediction.confidence``, scales ``pose_cov`` to the errors it
            measured and calls poses less plausible than its ``min_plausibility`` invalid. None: no confidence, ``pose_cov`` as
            the solver gives it.
        coarse_scale: two-stage inference (:mod:`mvpvnet.predict.windows`): the network first runs over the whole
            image at this scale to find the object, then at full scale on a window around it in each view (each
            network input); an input whose coarse pass finds nothing is run whole, and a frame its windows give no
            valid pose is predicted again on whole images (the coarse pass may have found something else). For a
            network trained at this scale too (``augment.coarse_p``; stored in training checkpoints as ``two_stage``, read by
            ``from_checkpoint``). None: one stage, the whole image at full scale.
        window_px: (height, width), the smallest full-scale window of the two-stage inference: the network's
            training crops (``augment.crop_px``); a window is also at least twice the object's coarse box.
        epipolar_windows: "parallel" with ``depth_range_m``: the reference camera's images first, then each other
            camera's at full scale only in a window around the stretch of the reference camera's ray through the
            object between the depths it can be at (``mvpvnet.predict.windows.epipolar_windows``); a frame whose
            windows give no valid pose, or whose pose does not rest on the reference camera, is predicted again on
            whole images. False: every camera's whole image.
        locator: the network's object locator (:mod:`mvpvnet.nets.locator`; stored in training checkpoints, read by
            ``from_checkpoint``), or its dict form: the network runs to its 1/4-resolution features over each
            whole image, and the rest of its decoder only in a window around the object they show
            (:func:`mvpvnet.predict.windows.located_groups`: there the outputs are the whole image's); an image
            where it finds nothing is decoded whole, and a frame its windows give no valid pose is predicted
            again on whole images. It replaces the coarse pass; with epipolar windows it finds the reference
            camera's object, the other cameras are decoded on their epipolar windows. None, or a runtime
            other than "torch": every image decoded whole.
        image_size: (width, height) of the images ``K`` belongs to: images of another size are refused, and the principal
            point is not tested (a crop's lies anywhere). None: it must lie in the central part of the image.
        runtime: what runs the network: "torch", or "onnxruntime" (the optional ``onnxruntime`` package, CPU only:
            the inference copy exported in memory, on as many threads as PyTorch has now, waiting without spinning).
        optimize: run a ``PVNet`` as an inference copy (``mvpvnet.nets.fuse.inference_copy``: batch norms
            folded into the convolutions, channels-last), made here: later changes to ``net``'s weights
            need a new Predictor. False runs ``net`` as given.

    View rejection: a view whose own evidence fails (its mask or voting support, the tests of the validity
    rule that need no pose) is dropped before the solve; the others are solved jointly, and when the
    evidence does not support that pose, the pose is solved again from fewer views -- every subset of up
    to four views, more views first, then the lower summed view score -- down to one view. The first
    supported pose is returned, with ``views_used`` and ``view_errors`` saying which views were left out
    and why; a frame fails only when no set of views gives a supported pose (the solve of them all is
    then kept for inspection). Within one solve, the solver's own variance test may reject a view too.

    Validity: a prediction is ``valid`` only when the solve converged to a finite pose and the evidence
    of every used view supports it (:func:`mvpvnet.predict.validity.evidence_error`: mask size, voting
    support, keypoints in front of the camera, the chi-square reprojection test against the keypoint
    covariances). Images whose size does not fit K (principal point outside the central 30-70 % of the
    image in u or v: a 2x or 0.5x image, an 8x8 crop) are refused with a ValueError.
    """

    def __init__(
        self,
        net: PVNet,
        keypoints_3d,
        K,
        baseline,
        mode: str = "mono",
        priors=True,
        device=None,
        voting_kwargs: dict | None = None,
        pnp_kwargs: dict | None = None,
        min_mask_pixels: int = 50,
        detection_step: float = 0.01,
        unimodal_kwargs: dict | None = None,
        cov_floor_px2: float = 0.25,
        autocast_dtype: torch.dtype | None = None,
        min_inlier_ratio: float | None = None,
        max_mask_fraction: float | None = None,
        chi2_quantile: float | None = None,
        T_cam_ref=None,
        optimize: bool = True,
        keypoint_cov_scale: float = 1.0,
        depth_range_m=None,
        hull_points_3d=None,
        calibration=None,
        coarse_scale=None,
        window_px=(96, 128),
        runtime: str = "torch",
        epipolar_windows: bool = True,
        locator=None,
        image_size=None,
    ):
        if mode not in MODES:
            raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
        if not isinstance(net, torch.nn.Module) or not hasattr(net, "views") or not hasattr(net, "num_keypoints"):
            raise ValueError(f"net: expected a PVNet, got {type(net).__name__}")
        need_views = network_views(mode)
        if net.views != need_views:
            raise ValueError(f"net: mode {mode!r} needs a views={need_views} PVNet, got views={net.views}")
        kp3 = check_keypoints_3d(keypoints_3d, net.num_keypoints)
        self.views = image_views(mode)
        rig = None
        if T_cam_ref is not None:
            rig = check_rig(T_cam_ref, mode)
            self.views = len(rig)
        Ks = np.asarray(K, np.float64)
        if Ks.shape == (3, 3):
            Ks = np.stack([Ks] * self.views)
        if Ks.shape != (self.views, 3, 3) or not np.all(np.isfinite(Ks)):
            raise ValueError(f"K: expected (3, 3) or ({self.views}, 3, 3) finite intrinsics, got shape {np.shape(K)}")
        if rig is not None:
            self.T_cam_ref = rig
        elif self.views == 2:
            if baseline is None or not float(baseline) > 0:
                raise ValueError(f"baseline: mode {mode!r} needs a positive baseline (m), got {baseline!r}")
            self.T_cam_ref = [np.eye(4), stereo_right_transform(float(baseline))]
        else:
            self.T_cam_ref = [np.eye(4)]
        self.priors = check_priors(priors)
        min_mask_pixels = integer(min_mask_pixels, "min_mask_pixels", 1, 2 ** 31 - 1)
        if not float(cov_floor_px2) > 0:
            raise ValueError(f"cov_floor_px2: expected > 0, got {cov_floor_px2}")
        if not (math.isfinite(float(keypoint_cov_scale)) and float(keypoint_cov_scale) > 0):
            raise ValueError(f"keypoint_cov_scale: expected a finite number > 0, got {keypoint_cov_scale}")
        self.keypoint_cov_scale = float(keypoint_cov_scale)
        self.depth_range_m = depth_range_m = check_depth_range(depth_range_m)
        self.hull_points_3d = check_hull_points(hull_points_3d)
        self.calibration = None if calibration is None else FrameCalibration.from_dict(calibration, "calibration")
        self.coarse_scale, self.window_px = check_two_stage(coarse_scale, window_px)
        self.device = check_device(device) if device is not None else next(net.parameters()).device
        self.net = net.to(self.device).eval()
        self.optimized = bool(optimize) and isinstance(net, PVNet)
        if self.optimized:
            from ..nets.fuse import inference_copy
            self._forward_net = inference_copy(self.net)
        else:
            self._forward_net = self.net
        if runtime not in RUNTIMES:
            raise ValueError(f"runtime: expected one of {RUNTIMES}, got {runtime!r}")
        if runtime == "onnxruntime":
            if self.device.type != "cpu" or not isinstance(net, PVNet):
                raise ValueError(f"runtime: 'onnxruntime' runs a PVNet on the CPU, got a {type(net).__name__} on "
                                 f"{self.device}")
            self._forward_net = onnxruntime_network(self._forward_net, threads=torch.get_num_threads())
        self.runtime = runtime
        self.image_size = check_size(image_size, "image_size")
        self.locator = None if locator is None or runtime != "torch" or not isinstance(net, PVNet) else \
            Locator.from_dict(locator, "locator", self.net.conv4s[0].out_channels)
        # the other cameras look only along the reference camera's ray through the object: a rig and the depths
        # the object can be at (the training depths, widened by the validity rule's margin) are needed
        self._epipolar = bool(epipolar_windows) and mode == "parallel" and depth_range_m is not None
        self._search_depths = None if depth_range_m is None else \
            (depth_range_m[0] / DEPTH_MARGIN, depth_range_m[1] * DEPTH_MARGIN)
        self.mode = mode
        self.keypoints_3d = kp3
        self.K = Ks
        self.baseline = None if baseline is None else float(baseline)
        self.voting_kwargs = {"seed": 0, **(voting_kwargs or {})}
        try:  # a bad option fails here, not at the first prediction
            check_options(**{k: v for k, v in self.voting_kwargs.items() if k in VOTING_OPTIONS})
        except ValueError as e:
            raise ValueError(f"voting_kwargs: {e}") from None
        if "backend" in self.voting_kwargs:
            from ..voting.stages import check_backend
            try:
                check_backend(self.voting_kwargs["backend"], self.device)
            except ValueError as e:
                raise ValueError(f"voting_kwargs: {e}") from None
        self.pnp_kwargs = {"weighting": "mahalanobis", "init": "lowest_variance", "reject_ratio": 10.0, **(pnp_kwargs or {})}
        self.min_mask_pixels = int(min_mask_pixels)
        self.detection_step = float(detection_step)
        # the prior votes too: it follows the voting's backend unless told otherwise
        backend = {"backend": self.voting_kwargs["backend"]} if "backend" in self.voting_kwargs else {}
        self.unimodal_kwargs = {"seed": 0, **backend, **(unimodal_kwargs or {})}
        self.cov_floor_px2 = float(cov_floor_px2)
        self.autocast_dtype = autocast_dtype
        self.min_inlier_ratio = MIN_INLIER_RATIO if min_inlier_ratio is None else float(min_inlier_ratio)
        self.max_mask_fraction = MAX_MASK_FRACTION if max_mask_fraction is None else float(max_mask_fraction)
        self.chi2_quantile = CHI2_QUANTILE if chi2_quantile is None else chi2_quantile
        if not 0.0 <= self.min_inlier_ratio <= 1.0:
            raise ValueError(f"min_inlier_ratio: expected in [0, 1], got {min_inlier_ratio}")
        if not 0.0 < self.max_mask_fraction <= 1.0:
            raise ValueError(f"max_mask_fraction: expected in (0, 1], got {max_mask_fraction}")
        if self.chi2_quantile is not False and not 0.0 < float(self.chi2_quantile) < 1.0:
            raise ValueError(f"chi2_quantile: expected in (0, 1) or False (no test), got {chi2_quantile}")

    @property
    def validity_rule(self) -> ValidityRule:
        """The thresholds of the validity rule (:mod:`mvpvnet.predict.validity`) this predictor applies."""
        return ValidityRule(self.min_mask_pixels, self.max_mask_fraction, self.min_inlier_ratio, self.chi2_quantile,
                            depth_range_m=self.depth_range_m)

    @property
    def view_names(self) -> tuple:
        """Names of the views in messages: left, right, then camera 2, camera 3, ..."""
        return ("left", "right", *(f"camera {v}" for v in range(2, self.views)))[:self.views]

    @classmethod
    def from_checkpoint(cls, path, keypoints_3d=None, K=None, baseline=None, mode: str | None = None,
                        map_location="cpu", **kwargs) -> "Predictor":
        """Build from a checkpoint dict with ``model_config`` and ``model_state`` (and optionally
        ``keypoints_3d``, ``K``, ``baseline``, ``min_mask_pixels``, ``keypoint_cov_scale``); arguments given
        here win.

        ``mode`` defaults to "stereo" for a views=2 net and "mono" otherwise. The checkpoint's ``K``
        is that of the images the network was trained on (after ``data.image_scale``, stored as
        ``image_scale``): feed images of that size, or pass the ``K`` of yours. The file is unpickled
        (it holds numpy arrays): load only checkpoints you trust.
        """
        try:
            ck = ckpt.load(path, require=ckpt.PREDICTION_KEYS, map_location=map_location)
        except FileNotFoundError as e:
            raise ValueError(f"path: no such checkpoint {path!r}") from e
        except ValueError as e:
            raise ValueError(f"path: {e}") from None
        net = ckpt.build_net(ck, source=f"path: {path}")
        keypoints_3d = ck.get("keypoints_3d") if keypoints_3d is None else keypoints_3d
        k_from_checkpoint = K is None
        K = ck.get("K") if K is None else K
        baseline = ck.get("baseline") if baseline is None else baseline
        for name, value in (("keypoints_3d", keypoints_3d), ("K", K)):
            if value is None:
                raise ValueError(f"{name}: not in checkpoint {path}; pass it to from_checkpoint")
        if mode is None:
            mode = default_system(net.views)
        kwargs = {**ckpt.predictor_kwargs(ck, mode), **kwargs}
        size = ck.get("image_size") if k_from_checkpoint else None
        pred = cls(net, keypoints_3d, K, baseline, mode=mode, **{"image_size": size, **kwargs})
        pred._k_source = f"the checkpoint {path}" if k_from_checkpoint else "K"
        return pred

    # -- input handling -------------------------------------------------------------------------
    def _sync(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    # -- prediction -----------------------------------------------------------------------------
    def predict(self, left, right=None, *more):
        """Predict the pose from ``left`` (and ``right`` for "parallel" / "stereo"; with a rig of V > 2
        cameras the images of cameras 2 ... V-1 follow, in the order of ``T_cam_ref``).

        Images: numpy uint8 RGB (H, W, 3) or (B, H, W, 3), or tensors (3, H, W) / (B, 3, H, W) (uint8,
        or float in [0, 1]), on any device; all views of one size. Returns a ``PosePrediction``, or a
        list of them for a batch.
        """
        if self.mode == "mono" and right is not None:
            raise ValueError("right: mode 'mono' uses the left image only; pass right=None")
        if self.views >= 2 and right is None:
            raise ValueError(f"right: mode {self.mode!r} needs the right image")
        images = [left] if self.views == 1 else [left, right, *more]
        if len(images) != self.views:
            raise ValueError(f"images: this predictor's rig has {self.views} cameras, got {len(images)} images")
        return self.predict_views(images)

    def predict_views(self, images):
        """Predict the pose from one image (batch) per camera, in the order of the rig's views (the
        reference camera first); the form of ``predict`` for any number of cameras."""
        t_start = time.perf_counter()
        if isinstance(images, (np.ndarray, torch.Tensor)) or len(images) != self.views:
            n = "an array" if isinstance(images, (np.ndarray, torch.Tensor)) else f"{len(images)} images"
            raise ValueError(f"images: expected a sequence of {self.views} images (one per camera), got {n}")
        names = self.view_names
        xs, batched = [], None
        for v, img in enumerate(images):
            x_v, b_v = as_image_batch(img, names[v])
            if v and (x_v.shape != xs[0].shape or b_v != batched):
                raise ValueError(f"{names[v]}: shape {tuple(x_v.shape)} does not match left {tuple(xs[0].shape)}")
            xs.append(x_v)
            batched = b_v
        B, _, H, W = xs[0].shape
        check_image_size(self.K, H, W, getattr(self, "_k_source", "K"), self.image_size)
        if B == 0:
            return []
        prep_ms = (time.perf_counter() - t_start) * 1e3 / B
        results = self._predict_batch(xs, prep_ms, windows=True)
        # windows that gave no valid pose (the coarse pass may have found something else), or epipolar windows of
        # a reference view the pose does not rest on: the frame again, on whole images
        windowed = self.coarse_scale is not None or self.locator is not None
        retry = [b for b, p in enumerate(results) if (windowed and not p.valid)
                 or (self._epipolar and not (p.valid and p.views_used[0]))]
        if retry:
            again = self._predict_batch([x_v[retry] for x_v in xs], 0.0, windows=False)
            for b, pred in zip(retry, again):
                pred.timings_ms = {k: v + results[b].timings_ms[k] for k, v in pred.timings_ms.items()}
                results[b] = pred
        return results if batched else results[0]

    def _predict_batch(self, xs, prep_ms: float, windows: bool) -> list:
        """PosePredictions of one (B, 3, H, W) batch per view: with the windows this predictor looks through (two
        stages, epipolar windows), or (``windows`` False) on whole images."""
        B, _, H, W = xs[0].shape
        V = self.views
        with torch.inference_mode():
            self._sync()
            t0 = time.perf_counter()
            xs = [x_v.to(self.device) for x_v in xs]
            # "parallel": every camera's images in one batch (V*B, 3, H, W); "stereo": stacked channels
            x = torch.cat(xs, 1 if self.mode == "stereo" else 0)
            rig = (self.views, self.K, self.T_cam_ref, self._search_depths) if self._epipolar and windows else None
            if self.locator is not None and windows:
                groups = located_groups(lambda t: self._forward(t, "encode"), lambda *t: self._forward(t, "decode"),
                                        self.locator, x, self.window_px, rig)
            else:
                groups = network_groups(self._forward, x, self.coarse_scale if windows else None, self.window_px, rig)
            self._sync()
            stages = {"network": (time.perf_counter() - t0) * 1e3, "priors": 0.0, "voting": 0.0}
            Kp = self.net.num_keypoints
            means, covs = np.zeros((B, V, Kp, 2)), np.zeros((B, V, Kp, 2, 2))
            kvalid, ratios = np.zeros((B, V, Kp), bool), np.zeros((B, V, Kp))
            masks, mask_scores = np.zeros((B, V, H, W), bool), np.zeros((B, V))
            for items, wins, out in groups:
                votes = self._votes(out, stages)
                for n, i in enumerate(items):
                    win = wins[n] if wins is not None else None
                    x0, y0 = (win.x0, win.y0) if win is not None else (0, 0)
                    for j in range(out.seg.shape[1]):  # the views of one network input
                        b, v = (i % B, i // B) if self.mode == "parallel" else (i, j)
                        mean, cov, ok, ratio, mask, score = (a[n, j] for a in votes)
                        means[b, v] = mean + (x0, y0)  # the window's offset: its K's principal point
                        covs[b, v], kvalid[b, v], ratios[b, v], mask_scores[b, v] = cov, ok, ratio, score
                        masks[b, v, y0:y0 + mask.shape[0], x0:x0 + mask.shape[1]] = mask
        covs = (covs + self.cov_floor_px2 * np.eye(2)) * self.keypoint_cov_scale
        shared = {k: t / B for k, t in stages.items()}
        results = []
        for b in range(B):
            tp = time.perf_counter()
            pred = self._solve(means[b], covs[b], kvalid[b], masks[b], ratios[b], mask_scores[b])
            pnp_ms = (time.perf_counter() - tp) * 1e3
            pred.timings_ms = dict(shared, pnp=pnp_ms)
            pred.timings_ms["total"] = prep_ms + sum(shared.values()) + pnp_ms
            results.append(pred)
        return results

    def _forward(self, x, part: str = "forward"):
        """The network on (n, C, h, w) inputs: (seg (n, views, 2, h, w), field (n, views, K, 2, h, w)), float; or a
        part of it: "encode" (x an input), "decode" (x its encoding) -- ``PVNet.encode`` / ``decode``."""
        if self.optimized:  # the inference copy's weights are channels-last: so are its inputs
            cl = torch.channels_last
            x = tuple(t.contiguous(memory_format=cl) for t in x) if part == "decode" else x.contiguous(memory_format=cl)
        with torch.autocast(self.device.type, dtype=self.autocast_dtype, enabled=self.autocast_dtype is not None):
            if part == "encode":
                return self._forward_net.encode(x)
            out = self._forward_net(x) if part == "forward" else \
                self._forward_net.split_outputs(self._forward_net.decode(*x))
        return PVNetOutput(out.seg.float(), out.vector_field.float())

    def _votes(self, out, stages: dict):
        """Priors and voting of one group of network outputs (n inputs, nv views each, h x w): per input and
        view, as numpy arrays (n, nv, ...): keypoint means (px of the group's images), covariances, validity,
        inlier ratios, masks and the masks' mean object probability. Adds the stages' milliseconds."""
        n, nv, _, h, w = out.seg.shape
        seg, vf = out.seg.reshape(n * nv, 2, h, w), out.vector_field.reshape(n * nv, -1, 2, h, w)
        t1 = time.perf_counter()
        if "detection" in self.priors:
            mask = enforce_detection(seg, self.min_mask_pixels, self.detection_step)
        else:
            mask = seg[:, 1] > seg[:, 0]
        if "unimodal" in self.priors:
            mask = unimodal_mask(mask, vf, **self.unimodal_kwargs)
        self._sync()
        t2 = time.perf_counter()
        vote = ransac_voting(mask, vf, **self.voting_kwargs)
        self._sync()
        t3 = time.perf_counter()
        stages["priors"] += (t2 - t1) * 1e3
        stages["voting"] += (t3 - t2) * 1e3
        # how sure the segmentation is of the pixels the mask kept: a false detection is a weaker one
        fg = torch.softmax(seg, 1)[:, 1]
        kept = mask.to(fg.dtype)
        score = (fg * kept).sum((1, 2)) / kept.sum((1, 2)).clamp_min(1)
        shape = lambda a: a.cpu().numpy().reshape(n, nv, *a.shape[1:])  # noqa: E731
        return (shape(vote.mean.double()), shape(vote.cov.double()), shape(vote.valid), shape(vote.inlier_ratio.double()),
                shape(mask), shape(score.double()))

    def _solve(self, mean, cov, kvalid, masks, ratios=None, mask_scores=None) -> PosePrediction:
        setup = FrameSetup(self.keypoints_3d, self.K, self.T_cam_ref, self.pnp_kwargs, self.validity_rule,
                           self.view_names, self.hull_points_3d)
        pred = solve_frame(setup, mean, cov, kvalid, masks, ratios, mask_scores)
        pred.keypoint_inlier_ratio = ratios
        pred.mask_score = mask_scores
        if self.calibration is not None:  # a valid pose is a finite, converged solve
            x = frame_features(pred, self.keypoints_3d, self.K, self.T_cam_ref, self.hull_points_3d,
                               self.depth_range_m) if pred.valid else None
            apply_calibration(self.calibration, pred, x)
        return pred

    def __repr__(self) -> str:
        return (f"Predictor(mode={self.mode!r}, views={self.views}, backbone={self.net.backbone_name!r}, K={len(self.keypoints_3d)}, "
                f"priors={sorted(self.priors)}, device={str(self.device)!r})")
