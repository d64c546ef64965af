"""Parsed policies for ``/predict`` and ``/policy``, kept by checkpoint id under a byte budget.

A checkpoint never changes once stored, so its id is the whole key: a cached policy is used without
reading its bytes again. The least recently used go first when the budget (``predict_cache_bytes``)
would be exceeded; one larger than the whole budget is served and not kept.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable
from typing import Generic, TypeVar

T = TypeVar("T")


class PolicyCache(Generic[T]):
    def __init__(self, max_bytes: int):
        self.max_bytes = max_bytes
        self.bytes = 0
        self._entries: OrderedDict[str, tuple[T, int]] = OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._entries)

    def get(self, checkpoint_id: str, load: Callable[[str], tuple[T, int]]) -> T:
        """The cached value for ``checkpoint_id``, or ``load(checkpoint_id)``'s (value, size in bytes),
        kept if it fits. ``load`` runs outside the lock: two requests may both load a new checkpoint."""
        with self._lock:
            entry = self._entries.get(checkpoint_id)
            if entry is not None:
                self._entries.move_to_end(checkpoint_id)
                return entry[0]
        value, size = load(checkpoint_id)
        if size > self.max_bytes:
            return value
        with self._lock:
            if checkpoint_id not in self._entries:
                self._entries[checkpoint_id] = (value, size)
                self.bytes += size
            while self.bytes > self.max_bytes:
                _, (_, evicted) = self._entries.popitem(last=False)
                self.bytes -= evicted
        return value
