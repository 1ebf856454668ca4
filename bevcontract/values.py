"""Value equality for the dataclasses that hold numpy arrays.

Why: a dataclass's generated ``__eq__`` compares its fields as a tuple, which for an array field
asks numpy for the truth value of an element-wise comparison and raises. gymnasium's env checker
compares infos with ``==`` (reset / step determinism), and the env's info carries these objects
(route view, ground-truth BEV, world state, the perceived frame), so they need value equality:
equal when every field is equal, arrays by shape, dtype and values (NaN equal to NaN).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np


def values_equal(a: Any, b: Any) -> bool:
    """``a == b`` as values: arrays, tuples, lists, dicts and dataclasses compared field by field."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)) or a.shape != b.shape or a.dtype != b.dtype:
            return False
        return bool(np.array_equal(a, b, equal_nan=a.dtype.kind in "fc"))
    if isinstance(a, (tuple, list)):
        return type(a) is type(b) and len(a) == len(b) and all(values_equal(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(values_equal(a[k], b[k]) for k in a)
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        return type(a) is type(b) and all(values_equal(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    return bool(a == b)


class ArrayFieldsEq:
    """Mixin: value equality (:func:`values_equal`) for a dataclass declared with ``eq=False``.

    Unhashable, like any mutable value with array fields.
    """

    __hash__ = None  # type: ignore[assignment]

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(values_equal(getattr(self, f.name), getattr(other, f.name)) for f in dataclasses.fields(self))  # type: ignore[arg-type]
