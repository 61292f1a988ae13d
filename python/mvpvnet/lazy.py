"""Lazily imported public names: a package lists name -> module and gets its module ``__getattr__``."""
from __future__ import annotations

from importlib import import_module
from typing import Callable, Mapping, MutableMapping


def lazy_getattr(package: str, table: Mapping[str, str], namespace: MutableMapping) -> Callable:
    """A module-level ``__getattr__`` for ``package``: ``table[name]`` (an absolute module, or one relative
    to ``package`` like ``".run"``) is imported on first use and the value cached in ``namespace``
    (the package's ``globals()``), so heavy modules such as PyTorch load only when needed."""
    def __getattr__(name: str):
        module = table.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(import_module(module, package), name)
        namespace[name] = value
        return value
    return __getattr__
