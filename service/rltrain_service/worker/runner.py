"""One worker: claim a job, train it with heartbeats, record how it ended, take the next.

Cancel is cooperative: the heartbeat thread sees ``cancel_requested`` and raises the stop flag, which
the training loop polls every few hundredths of a second. A job whose training raises ends ``failed``
with the error recorded, and the worker carries on.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import traceback

from rltrain_service.agents.trainer import run_training
from rltrain_service.db.engine import Database
from rltrain_service.jobs.queue import (
    Claim,
    LeaseLost,
    claim_next_job,
    finish_job,
    heartbeat,
    load_claimed_job,
    requeue_expired_leases,
)
from rltrain_service.jobs.spec import training_config
from rltrain_service.jobs.status import JobStatus
from rltrain_service.settings import Settings
from rltrain_service.worker.hooks import JobHooks

log = logging.getLogger("rltrain.worker")


class Heartbeat(threading.Thread):
    """Renews the lease and turns a cancel request or a lost lease into the stop flag."""

    def __init__(self, db: Database, claim: Claim, settings: Settings, stop: threading.Event,
                 shutdown: threading.Event):
        super().__init__(daemon=True, name=f"heartbeat-{claim.job_id}")
        self.db, self.claim, self.settings, self.stop = db, claim, settings, stop
        self.shutdown = shutdown
        self.finished = threading.Event()
        self.cancelled = False
        self.lease_lost = False

    def run(self) -> None:
        while not self.finished.wait(self.settings.heartbeat_interval):
            if self.shutdown.is_set():
                self.stop.set()
            try:
                if heartbeat(self.db, self.claim, self.settings.lease_seconds):
                    self.cancelled = True
                    self.stop.set()
            except LeaseLost:
                self.lease_lost = True
                self.stop.set()
                return
            except Exception:  # a transient database error: try again at the next beat
                log.exception("heartbeat for %s failed", self.claim.job_id)


class Worker:
    """Runs jobs one after another until ``shutdown`` is set."""

    def __init__(self, settings: Settings, shutdown: threading.Event | None = None, name: str | None = None):
        self.settings = settings
        self.db = Database(settings.resolved_database_url())
        self.shutdown = shutdown or threading.Event()
        self.worker_id = name or f"{socket.gethostname()}:{os.getpid()}"

    def run(self) -> None:
        try:
            while not self.shutdown.is_set():
                if not self.run_one():
                    self.shutdown.wait(self.settings.poll_interval)
        finally:
            self.db.dispose()

    def run_one(self) -> bool:
        """Claim and run one job; return False when the queue was empty."""
        for job_id in requeue_expired_leases(self.db, self.settings.max_attempts):
            log.warning("job %s: its worker's lease expired; requeued or failed", job_id)
        claim = claim_next_job(self.db, self.worker_id, self.settings.lease_seconds)
        if claim is None:
            return False
        log.info("worker %s runs job %s (attempt %d)", self.worker_id, claim.job_id, claim.attempt)
        try:
            self.execute(claim)
        except LeaseLost:
            log.warning("job %s: lease lost; another worker owns it now", claim.job_id)
        return True

    def execute(self, claim: Claim) -> None:
        job = load_claimed_job(self.db, claim)
        stop = threading.Event()
        hooks = JobHooks(self.db, claim, self.settings.metrics_flush_interval, job.checkpoint_keep_last, stop)
        beat = Heartbeat(self.db, claim, self.settings, stop, self.shutdown)
        beat.start()
        try:
            result = run_training(training_config(job), hooks)
            hooks.result.update(solved=result.solved, mean_return_last_100=result.mean_return_last_100)
            hooks.timesteps, hooks.episodes = result.timesteps, result.episodes
            hooks.flush()
        except LeaseLost:
            raise
        except Exception as exc:
            if beat.lease_lost:
                raise LeaseLost(claim.job_id) from exc
            message = f"{type(exc).__name__}: {exc}"
            log.error("job %s failed: %s\n%s", claim.job_id, message, traceback.format_exc())
            finish_job(self.db, claim, JobStatus.FAILED, error_code="training_error", error_message=message,
                       pending=hooks.take_pending())
            return
        finally:
            beat.finished.set()
            beat.join()
        if beat.lease_lost:
            raise LeaseLost(claim.job_id)
        if not result.stopped:
            finish_job(self.db, claim, JobStatus.SUCCEEDED)
        elif beat.cancelled:
            finish_job(self.db, claim, JobStatus.CANCELLED)
        else:
            # Shutting down: hand the job back to the queue rather than leave it running with nobody on it.
            finish_job(self.db, claim, JobStatus.QUEUED)
