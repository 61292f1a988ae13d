"""Former home of the published TOD results, kept for one release: use :mod:`mvpvnet.eval.published`."""
from __future__ import annotations

from .eval.published import METHODS, METRICS, OBJECTS, PUBLISHED, SOURCE, published_value

__all__ = ["OBJECTS", "METHODS", "METRICS", "SOURCE", "PUBLISHED", "published_value"]
