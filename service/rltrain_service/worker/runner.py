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
import time
import traceback
from collections.abc import Callable, Mapping
from typing import Any

from rltrain_service.agents.trainer import run_training
from rltrain_service.db.engine import Database
from rltrain_service.jobs.queue import (
    Claim,
    LeaseLost,
    add_log,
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
from rltrain_service.worker.resume import latest_resume_point

log = logging.getLogger("rltrain.worker")


class Heartbeat(threading.Thread):
    """Renews the lease and turns a cancel request or a lost lease into the stop flag."""

    def __init__(self, db: Database, claim: Claim, settings: Settings, hooks: JobHooks,
                 shutdown: threading.Event, running_seconds: float):
        super().__init__(daemon=True, name=f"heartbeat-{claim.job_id}")
        self.db, self.claim, self.settings, self.hooks = db, claim, settings, hooks
        self.shutdown = shutdown
        self.finished = threading.Event()
        self.base_seconds = running_seconds  # training time of earlier attempts
        self.started = time.monotonic()

    def running_seconds(self) -> float:
        return self.base_seconds + time.monotonic() - self.started

    def run(self) -> None:
        while not self.finished.wait(self.settings.heartbeat_interval):
            if self.shutdown.is_set():
                self.hooks.request_stop("shutdown")
            try:
                reply = heartbeat(self.db, self.claim, self.settings.lease_seconds, self.running_seconds())
                if reply.cancel_requested:
                    self.hooks.request_stop("cancel")
                elif reply.pause_requested:
                    self.hooks.request_stop("pause")
                if reply.time_limit_seconds is not None and self.running_seconds() > reply.time_limit_seconds:
                    self.hooks.request_stop("timeout")
            except LeaseLost:
                self.hooks.request_stop("lease_lost")
                return
            except Exception:  # a transient database error: try again at the next beat
                log.exception("heartbeat for %s failed", self.claim.job_id)


class Worker:
    """Runs jobs one after another until ``shutdown`` is set."""

    def __init__(self, settings: Settings, shutdown: threading.Event | None = None, name: str | None = None,
                 wakeup: Any = None, on_commit: Callable[[Mapping[str, int]], None] | None = None):
        self.settings = settings
        self.wakeup = wakeup  # an Event-like object set when a job is queued, or None: poll only
        # on_commit: called after each write that appended events (``serve`` passes a CommitNotifier, so
        # the API sends them at once)
        self.db = Database(settings.resolved_database_url(), on_commit=on_commit)
        self.shutdown = shutdown or threading.Event()
        self.worker_id = name or f"{socket.gethostname()}:{os.getpid()}"

    def run(self) -> None:
        try:
            while not self.shutdown.is_set():
                try:
                    busy = self.run_one()
                except Exception:  # the database went away or stayed locked: wait and try again
                    log.exception("worker %s: queue poll failed; retrying", self.worker_id)
                    busy = False
                if not busy:
                    self._wait_for_work()
        finally:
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
        hooks = JobHooks(self.db, claim, self.settings.metrics_flush_interval, job.checkpoint_keep_last,
                         threading.Event())
        resume = latest_resume_point(self.db, job.id)
        if resume is not None:
            checkpoint_id, tensors, metadata = resume
            hooks.timesteps, hooks.episodes = metadata["context"]["timesteps"], metadata["context"]["episodes"]
            add_log(self.db, job.id, "info", f"attempt {claim.attempt} resumes from checkpoint {checkpoint_id} "
                                             f"at timestep {hooks.timesteps}")
        beat = Heartbeat(self.db, claim, self.settings, hooks, self.shutdown, job.running_seconds)
        beat.start()
        try:
            result = run_training(training_config(job), hooks, resume[1:] if resume else None)
            hooks.result.update(solved=result.solved, mean_return_last_100=result.mean_return_last_100)
            hooks.timesteps, hooks.episodes = result.timesteps, result.episodes
        except LeaseLost:
            raise
        except Exception as exc:
            if hooks.stop_reason == "lease_lost":
                raise LeaseLost(claim.job_id) from exc
            message = f"{type(exc).__name__}: {exc}"
            log.error("job %s failed: %s\n%s", claim.job_id, message, traceback.format_exc())
            finish_job(self.db, claim, JobStatus.FAILED, error_code="training_error", error_message=message,
                       progress=hooks.take_progress())
            return
        finally:
            beat.finished.set()
            beat.join()
        if hooks.stop_reason == "lease_lost":
            raise LeaseLost(claim.job_id)
        error_code = error_message = None
        if not result.stopped:
            status = JobStatus.SUCCEEDED
        elif hooks.stop_reason == "cancel":
            status = JobStatus.CANCELLED
        elif hooks.stop_reason == "pause":
            status = JobStatus.PAUSED
        elif hooks.stop_reason == "timeout":
            status, error_code = JobStatus.FAILED, "timeout"
            error_message = f"training ran past its time limit of {job.time_limit_seconds} s"
        else:
            # Shutting down: the trainer saved a checkpoint; the job goes back to the queue at once and the
            # next worker resumes from it.
            status = JobStatus.QUEUED
        # The last metrics and progress go into the transaction that ends the job.
        finish_job(self.db, claim, status, error_code=error_code, error_message=error_message,
                   progress=hooks.take_progress())
