"""Datasets: the TOD reader (:mod:`.tod`), the synthetic generator (:mod:`.synth`) and the training
items built from them (:mod:`.views`, loaded on first use: it needs PyTorch)."""
from importlib import import_module as _import_module

_LAZY = {"ViewSampleSet": "views", "view_layout": "views", "resize_views": "views", "sample_views": "views",
         "split_indices": "views"}

__all__ = sorted(_LAZY)


def __getattr__(name):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'mvpvnet.data' has no attribute {name!r}")
    value = getattr(_import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value
