"""Datasets: the TOD reader (:mod:`.tod`), the synthetic generator (:mod:`.synth`) and the training
items built from them (:mod:`.views`, loaded on first use: it needs PyTorch)."""
from ..lazy import lazy_getattr

_LAZY = {"ViewSampleSet": ".views", "view_layout": ".views", "resize_views": ".views", "sample_views": ".views",
         "split_indices": ".views"}

__all__ = sorted(_LAZY)


__getattr__ = lazy_getattr(__name__, _LAZY, globals())
