"""A small cache keyed on the identity of a frame's images array.

Why identity: within a robustness run the clean frame and its radar-only corrupted variants share
one ``images`` array object (corruptions return new arrays, never edit in place: the contract's
rule), so "the same array object" is a free and exact test for "the same pixels". An entry dies
with its array (``weakref.finalize``), so an id is never confused with a later array's, and at
most ``size`` entries are kept (least recently used first out).
"""

from __future__ import annotations

import weakref
from collections import OrderedDict
from typing import Generic, TypeVar

import numpy as np
from numpy.typing import NDArray

V = TypeVar("V")


class ArrayKeyedCache(Generic[V]):
    """``get(array, check)`` / ``put(array, check, value)``: ``check`` (bytes) must match too,
    e.g. the calibration that goes with the images."""

    def __init__(self, size: int = 8) -> None:
        self.size = size
        self._entries: OrderedDict[int, tuple[bytes, V]] = OrderedDict()

    def get(self, array: NDArray[np.generic], check: bytes) -> V | None:
        key = id(array)
        hit = self._entries.get(key)
        if hit is None or hit[0] != check:
            return None
        self._entries.move_to_end(key)
        return hit[1]

    def put(self, array: NDArray[np.generic], check: bytes, value: V) -> None:
        key = id(array)
        if key not in self._entries:
            weakref.finalize(array, self._entries.pop, key, None)
        self._entries[key] = (check, value)
        self._entries.move_to_end(key)
        while len(self._entries) > self.size:
            self._entries.popitem(last=False)

    def __len__(self) -> int:
        return len(self._entries)
