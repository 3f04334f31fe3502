"""Pickles read without running arbitrary code: only numpy arrays, plain containers and (for the
nuPlan DB's camera and lidar columns) list subclasses, which come back as plain lists."""

from __future__ import annotations

import collections
import io
import os
import pickle

import numpy as np

from .errors import ExportError

_NUMPY = {
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
}


class _ListLike(list):
    """Stands in for an unknown list subclass (e.g. a devkit type): its items, as a list."""

    def __setstate__(self, state):
        pass


class _Unpickler(pickle.Unpickler):
    def __init__(self, f, lists_for_unknown: bool):
        super().__init__(f)
        self._lists = lists_for_unknown

    def find_class(self, module, name):
        if (module, name) in _NUMPY:
            module = module.replace("numpy.core", "numpy._core") if hasattr(np, "_core") else module
            return super().find_class(module, name)
        if (module, name) == ("collections", "OrderedDict"):
            return collections.OrderedDict
        if (module, name) == ("copyreg", "_reconstructor"):
            return _reconstructor
        if self._lists:
            return _ListLike
        raise pickle.UnpicklingError(f"refusing to load {module}.{name} (only numpy arrays and plain containers are expected)")


def _reconstructor(cls, base, state):
    if base is list or cls is _ListLike:
        return _ListLike()
    raise pickle.UnpicklingError(f"refusing to reconstruct {cls!r} from {base!r}")


def loads(data: bytes, what: str, lists_for_unknown: bool = False):
    try:
        value = _Unpickler(io.BytesIO(data), lists_for_unknown).load()
    except Exception as e:
        raise ExportError(f"{what}: not a readable pickle: {e}") from e
    return _plain(value)


def _plain(v):
    if isinstance(v, _ListLike):
        return [_plain(x) for x in v]
    return v


def load_file(path: str, max_bytes: int):
    """A pickle file, bounded: a NAVSIM log is tens of MB."""
    if not os.path.isfile(path):
        raise ExportError(f"{path}: not found (or not a regular file)")
    size = os.path.getsize(path)
    if size > max_bytes:
        raise ExportError(f"{path}: {size} bytes, more than the {max_bytes} a log pickle may have")
    with open(path, "rb") as f:
        return loads(f.read(max_bytes + 1), path)
