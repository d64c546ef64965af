"""Where a claimed job trains: the executor seam between the claimer (``worker/runner.py``) and the
attempt (``worker/attempt.py``).

The claimer takes a job from the queue and hands its claim to an executor; the executor runs the
attempt somewhere under the job's lease and returns its outcome once the attempt has recorded it. The
database lease is the one recovery mechanism whatever the executor: an attempt that dies without a
word is found by its expired lease and requeued.

``LocalExecutor`` runs the attempt in the calling process: what every ``rltrain serve`` and
``rltrain worker`` process does today.
"""

from __future__ import annotations

import threading
from typing import Protocol

from rltrain_service.db.engine import Database
from rltrain_service.jobs.checkpoint_store import CheckpointStore
from rltrain_service.jobs.queue import Claim
from rltrain_service.settings import Settings
from rltrain_service.worker.attempt import Outcome, run_attempt, run_packed_attempt


class Executor(Protocol):
    def run(self, claim: Claim) -> Outcome:
        """Run one attempt at the claimed job (and at the jobs in ``claim.packed``, trained with it); return
        once its outcome is recorded (or its lease lost)."""
        ...

    def close(self) -> None:
        """Release what the executor holds; called once, when its claimer stops."""
        ...


class LocalExecutor:
    """Trains in this process, on the calling thread; ``shutdown`` makes a running attempt checkpoint and
    hand its job back to the queue. ``limit_memory``: run each job under its memory limit (only in a
    worker process of its own: the limit is the whole process's)."""

    def __init__(self, db: Database, store: CheckpointStore, settings: Settings, shutdown: threading.Event,
                 limit_memory: bool = False):
        self.db, self.store, self.settings, self.shutdown = db, store, settings, shutdown
        self.limit_memory = limit_memory

    def run(self, claim: Claim) -> Outcome:
        if claim.packed:  # jobs of a packed group, claimed together: they train as one batched model
            outcomes = run_packed_attempt(self.db, self.store, self.settings, [claim, *claim.packed],
                                          self.shutdown, self.limit_memory)
            return outcomes[0]
        return run_attempt(self.db, self.store, self.settings, claim, self.shutdown, self.limit_memory)

    def close(self) -> None:
        pass
