"""Submissions per minute per user, counted in this API process (a sliding window).

Only accepted submissions count: a slot is taken before the job is validated and stored (so concurrent
requests cannot overshoot the budget) and given back when the request is refused or replays an
earlier job.
"""

from __future__ import annotations

import math
import threading
import time
from collections import defaultdict, deque
from collections.abc import Iterator
from contextlib import contextmanager

from rltrain_service.errors import RateLimited

WINDOW_SECONDS = 60.0


class Slot:
    """A submission's place in its user's window; ``give_back()`` if the submission was not accepted."""

    def __init__(self, limiter: SubmissionLimiter, user: str, stamp: float):
        self._limiter, self._user, self._stamp = limiter, user, stamp

    def give_back(self) -> None:
        self._limiter._give_back(self._user, self._stamp)


class SubmissionLimiter:
    def __init__(self, per_minute: int):
        self.per_minute = per_minute
        self._seen: dict[str, deque[float]] = defaultdict(deque)
        self._lock = threading.Lock()

    @contextmanager
    def admit(self, user: str) -> Iterator[Slot]:
        """Hold a slot for one submission by ``user`` (or raise RateLimited with how long to wait); the
        slot goes back if the body raises."""
        slot = self._take(user)
        try:
            yield slot
        except BaseException:
            slot.give_back()
            raise

    def _take(self, user: str) -> Slot:
        now = time.monotonic()
        with self._lock:
            seen = self._seen[user]
            while seen and now - seen[0] >= WINDOW_SECONDS:
                seen.popleft()
            if len(seen) >= self.per_minute:
                retry = max(1, math.ceil(WINDOW_SECONDS - (now - seen[0])))
                raise RateLimited(f"more than {self.per_minute} submissions in a minute; retry in {retry} s", retry)
            seen.append(now)
            return Slot(self, user, now)

    def _give_back(self, user: str, stamp: float) -> None:
        with self._lock:
            try:
                self._seen[user].remove(stamp)
            except ValueError:  # already out of the window
                pass
