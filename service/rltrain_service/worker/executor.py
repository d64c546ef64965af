"""Where a claimed job trains: the executor seam between the claimer (``worker/runner.py``) and the
attempt (``worker/attempt.py``).

The claimer takes a job from the queue and hands its claim to an executor; the executor runs the
attempt somewhere under the job's lease and returns its outcome once the attempt has recorded it. The
database lease is the one recovery mechanism whatever the executor: an attempt that dies without a
word is found by its expired lease and requeued.

An executor also says where it can place jobs: ``nodes`` (registered for the API's submission check,
``jobs/capacity.py``), ``placement`` (whether a queued job fits now, later or never: the claim skips
what does not fit now) and ``has_room`` (whether to claim at all).

``LocalExecutor`` runs the attempt in the calling process, one at a time: what every ``rltrain serve``
and ``rltrain worker`` process does by default. ``RayExecutor`` (``worker/ray_executor.py``) runs each
attempt in a Ray actor, as many at once as the cluster has room for.
"""

from __future__ import annotations

import threading
from typing import Any, Protocol

from rltrain_service.db.engine import Database
from rltrain_service.jobs.capacity import NOW, Fit, Node, Verdict, missing, need_from, this_machine
from rltrain_service.jobs.checkpoint_store import CheckpointStore
from rltrain_service.jobs.queue import Claim
from rltrain_service.settings import Settings
from rltrain_service.worker.attempt import Outcome, run_attempt, run_packed_attempt


class Executor(Protocol):
    kind: str

    def nodes(self) -> list[Node]:
        """The nodes it places jobs on, with their totals."""
        ...

    def placement(self, spec: dict[str, Any]) -> Verdict:
        """Whether it can run the job with this stored spec now, later (its nodes are busy) or never."""
        ...

    def has_room(self) -> bool:
        """Whether it could start a job now (a claimer polls the queue only then)."""
        ...

    def run(self, claim: Claim) -> Outcome | None:
        """Run one attempt at the claimed job (and at the jobs in ``claim.packed``, trained with it): return
        its outcome once recorded (or its lease lost), or None when it goes on elsewhere, concurrently."""
        ...

    def close(self) -> None:
        """Release what the executor holds; called once, when its claimer stops."""
        ...


class LocalExecutor:
    """Trains in this process, on the calling thread; ``shutdown`` makes a running attempt checkpoint and
    hand its job back to the queue. ``limit_memory``: run each job under its memory limit (only in a
    worker process of its own: the limit is the whole process's)."""

    kind = "local"

    def __init__(self, db: Database, store: CheckpointStore, settings: Settings, shutdown: threading.Event,
                 limit_memory: bool = False):
        self.db, self.store, self.settings, self.shutdown = db, store, settings, shutdown
        self.limit_memory = limit_memory
        self.machine = this_machine()

    def nodes(self) -> list[Node]:
        return [self.machine]

    def placement(self, spec: dict[str, Any]) -> Verdict:
        """One job at a time, in this process: a job fits if this machine has what it asks for."""
        lacks = missing(need_from(spec), self.machine)
        if not lacks:
            return NOW
        return Verdict(Fit.NEVER, f"this worker's machine ({self.machine.node_id}) lacks {', '.join(lacks)}")

    def has_room(self) -> bool:
        return True

    def run(self, claim: Claim) -> Outcome:
        if claim.packed:  # jobs of a packed group, claimed together: they train as one batched model
            outcomes = run_packed_attempt(self.db, self.store, self.settings, [claim, *claim.packed],
                                          self.shutdown, self.limit_memory)
            return outcomes[0]
        return run_attempt(self.db, self.store, self.settings, claim, self.shutdown, self.limit_memory)

    def close(self) -> None:
        pass
