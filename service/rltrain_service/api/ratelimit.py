"""Submissions per minute per user, counted in this API process (a sliding window)."""

from __future__ import annotations

import math
import threading
import time
from collections import defaultdict, deque

from rltrain_service.errors import RateLimited

WINDOW_SECONDS = 60.0


class SubmissionLimiter:
    def __init__(self, per_minute: int):
        self.per_minute = per_minute
        self._seen: dict[str, deque[float]] = defaultdict(deque)
        self._lock = threading.Lock()

    def check(self, user: str) -> None:
        """Count one submission by ``user``, or raise RateLimited with how long to wait."""
        now = time.monotonic()
        with self._lock:
            seen = self._seen[user]
            while seen and now - seen[0] >= WINDOW_SECONDS:
                seen.popleft()
            if len(seen) >= self.per_minute:
                retry = max(1, math.ceil(WINDOW_SECONDS - (now - seen[0])))
                raise RateLimited(f"more than {self.per_minute} submissions in a minute; retry in {retry} s", retry)
            seen.append(now)
