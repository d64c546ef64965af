"""The claimer: requeue expired leases, claim the next job, hand it to the executor, take the next.

How and where a claimed job trains is the executor's (``worker/executor.py``); the claimer only keeps
the queue moving and never fails because one job did.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from typing import Any

from rltrain_service.agents.trainer import runtime
from rltrain_service.db.engine import Database
from rltrain_service.db.faults import is_transient, public_reason
from rltrain_service.jobs.capacity import REGISTER_SECONDS, register_executor, unregister_executor
from rltrain_service.jobs.checkpoint_store import checkpoint_store
from rltrain_service.jobs.queue import claim_next_job, requeue_expired_leases
from rltrain_service.settings import Settings
from rltrain_service.worker.executor import Executor, LocalExecutor

log = logging.getLogger("rltrain.worker")


class Worker:
    """Runs jobs one after another until ``shutdown`` is set."""

    def __init__(self, settings: Settings, shutdown: threading.Event | None = None, name: str | None = None,
                 wakeup: Any = None, limit_memory: bool = False, executor: Executor | None = None):
        self.settings = settings
        self.wakeup = wakeup  # an Event-like object set when a job is queued, or None: poll only
        self.db = Database.for_settings(settings)
        self.shutdown = shutdown or threading.Event()
        self.worker_id = name or f"{socket.gethostname()}:{os.getpid()}"
        if executor is None and settings.executor == "ray":
            from rltrain_service.worker.ray_executor import RayExecutor

            if self.wakeup is None:  # woken when an actor is free for the next job, not only by the poll
                self.wakeup = threading.Event()
            executor = RayExecutor(self.db, checkpoint_store(self.db), settings, self.shutdown,
                                   on_room=self.wakeup.set)
        self.executor: Executor = executor or LocalExecutor(self.db, checkpoint_store(self.db), settings,
                                                            self.shutdown, limit_memory=limit_memory)
        self._registered_at: float | None = None

    def run(self) -> None:
        try:
            while not self.shutdown.is_set():
                try:
                    busy = self.run_one()
                except Exception as exc:  # the database went away or stayed locked: wait and try again
                    if is_transient(exc):
                        log.warning("worker %s: queue poll failed (%s); retrying", self.worker_id, public_reason(exc))
                    else:
                        log.exception("worker %s: queue poll failed; retrying", self.worker_id)
                    busy = False
                if not busy:
                    self._wait_for_work()
        finally:
            self.executor.close()
            try:
                unregister_executor(self.db, self.worker_id)
            except Exception as exc:  # its row ages out by itself
                log.warning("worker %s: could not unregister (%s)", self.worker_id, public_reason(exc))
            self.db.dispose()

    def _wait_for_work(self) -> None:
        """Sleep until the next poll, or until the API says a job was queued."""
        if self.wakeup is None:
            self.shutdown.wait(self.settings.poll_interval)
            return
        # Clearing after waking and before claiming loses no signal: a job queued from here on is
        # either claimed by the next poll or sets the event again.
        self.wakeup.wait(self.settings.poll_interval)
        self.wakeup.clear()

    def register(self) -> None:
        """Renew this claimer's row in ``executors`` (what its nodes have) when it is due."""
        now = time.monotonic()
        if self._registered_at is None or now - self._registered_at >= REGISTER_SECONDS:
            register_executor(self.db, self.worker_id, self.executor.kind, self.executor.nodes())
            self._registered_at = now

    def run_one(self) -> bool:
        """Claim and run (or start) one job; return False when there was none to take."""
        for job_id in requeue_expired_leases(self.db, self.settings.max_attempts):
            log.warning("job %s: its worker's lease expired; requeued or failed", job_id)
        self.register()
        if not self.executor.has_room():
            return False
        claim = claim_next_job(self.db, self.worker_id, self.settings.lease_seconds, runtime(),
                               placement=self.executor.placement)
        if claim is None:
            return False
        log.info("worker %s runs job %s (attempt %d)%s", self.worker_id, claim.job_id, claim.attempt,
                 f", packed with {', '.join(c.job_id for c in claim.packed)}" if claim.packed else "")
        outcome = self.executor.run(claim)
        if outcome is not None and outcome.status is None:
            log.warning("job %s: lease lost; another worker owns it now", claim.job_id)
        return True
