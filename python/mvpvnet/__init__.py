"""mvpvnet: multi-view pixel-wise voting network for 6DoF pose of (transparent) objects.

The solver (``solve_pnp``, ``solve_stereo_pnp``, ``solve_multiview_pnp``, ``solve_stereo_pnp_batch``)
imports without PyTorch; the networks, voting and ``Predictor`` load on first use.
"""
import os as _os
import sys as _sys

from .lazy import lazy_getattr

# OpenMP threads that spin while they wait hold the cores a busy neighbour process needs, and both then run
# 8-11x slower; waiting asleep costs nothing measurable here (benchmarks/bench_inference.py). The runtime reads
# this once, when torch loads: so it is set only before that, and never over a value the environment gives.
if "torch" not in _sys.modules:
    _os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"

# public name -> module that defines it; loaded lazily so `import mvpvnet` stays light.
_LAZY = {
    "PnPResult": "mvpvnet.pnp.api",
    "solve_pnp": "mvpvnet.pnp.api",
    "solve_stereo_pnp": "mvpvnet.pnp.api",
    "solve_multiview_pnp": "mvpvnet.pnp.api",
    "solve_stereo_pnp_batch": "mvpvnet.pnp.api",
    "stereo_rig": "mvpvnet.pnp.api",
    "PVNet": "mvpvnet.nets.pvnet",
    "ransac_voting": "mvpvnet.voting.ransac",
    "VotingResult": "mvpvnet.voting.ransac",
    "Predictor": "mvpvnet.predict.predictor",
    "PosePrediction": "mvpvnet.predict.frame_pose",
    "TODDataset": "mvpvnet.data.tod",
    "StereoSample": "mvpvnet.data.tod",
    "SampleError": "mvpvnet.data.tod_labels",
    "iter_valid": "mvpvnet.data.tod",
    "leave_one_texture_out": "mvpvnet.data.splits",
    "read_tod_model": "mvpvnet.data.tod_labels",
    "evaluate_pose": "mvpvnet.eval.scoring",
    "summarize": "mvpvnet.eval.scoring",
    "write_report": "mvpvnet.eval.tables",
    "StereoRig": "mvpvnet.predict.rig",
    "CalibrationError": "mvpvnet.io.calibration",
    "predict_folder": "mvpvnet.predict.folder",
    "load_exported": "mvpvnet.predict.export",
}

__all__ = sorted(_LAZY) + ["__version__"]


__getattr__ = lazy_getattr(__name__, _LAZY, globals())


def __dir__():
    return __all__
