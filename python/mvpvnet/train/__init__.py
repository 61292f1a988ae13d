"""Training: the trainer (thesis §4.3 protocol, checkpoints, resume, DDP), the training items of each
system, the augmentations, the CSV logs. Names load on first use."""
from ..lazy import lazy_getattr

_LAZY = {
    "train": ".trainer", "Trainer": ".trainer", "TrainResult": ".trainer", "run_dir_for": ".runs",
    "ViewSampleSet": ".items", "view_layout": ".items", "resize_views": ".items", "sample_views": ".items",
    "Augmenter": ".augment", "TrainLogger": ".logs",
}

__all__ = sorted(_LAZY)

__getattr__ = lazy_getattr(__name__, _LAZY, globals())
