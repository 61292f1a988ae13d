"""Datasets: the TOD reader (:mod:`.tod`), the object catalogue (:mod:`.tod_objects`), the thesis's split
(:mod:`.splits`) and the synthetic generator in TOD's layout (:mod:`.synth`)."""
from ..lazy import lazy_getattr

_LAZY = {"TODDataset": ".tod", "StereoSample": ".tod", "SampleError": ".tod_labels", "iter_valid": ".tod",
         "read_tod_model": ".tod_labels", "TextureSplit": ".splits", "leave_one_texture_out": ".splits",
         "OBJECT_NAMES": ".tod_objects", "is_symmetric": ".tod_objects"}

__all__ = sorted(_LAZY)

__getattr__ = lazy_getattr(__name__, _LAZY, globals())
