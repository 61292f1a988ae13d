"""Inference: the ``Predictor`` (network -> priors -> voting -> PnP -> validity), a stereo rig's
calibration and rectification, frame sources, the files a prediction run writes, and network export.
Names load on first use (the network modules need PyTorch)."""
from ..lazy import lazy_getattr

_LAZY = {
    "Predictor": ".predictor", "PosePrediction": ".frame_pose", "MODES": ".predictor", "PRIORS": ".checks",
    "StereoRig": ".rig",
    "Frame": ".sources", "FrameSource": ".sources", "pair_source": ".sources", "folder_source": ".sources",
    "video_source": ".sources", "open_source": ".sources", "read_rgb": ".sources",
    "OUTPUT_FILES": ".outputs", "frame_record": ".outputs",
    "load_model": ".folder", "InputGeometry": ".input_geometry", "input_geometry": ".input_geometry",
    "input_predictor": ".input_geometry", "PredictRun": ".folder", "predict_folder": ".folder",
    "export_checkpoint": ".export", "export_network": ".export", "load_exported": ".export",
    "is_exported": ".export", "ExportedNetwork": ".export", "FORMATS": ".export",
}

__all__ = sorted(_LAZY)

__getattr__ = lazy_getattr(__name__, _LAZY, globals())
