"""One attempt at a claimed job, under its lease: resume, train with heartbeats, record how it ended.

This is what an executor runs, wherever it runs it (this process today; a Ray actor later): it needs
only the database, the claim and the settings, and it writes everything (metrics, checkpoints, the end
status) itself. Cancel is cooperative: the heartbeat thread sees ``cancel_requested`` and raises the
stop flag, which the training loop polls every few hundredths of a second. A job whose training raises
ends ``failed`` with the error recorded.
"""

from __future__ import annotations

import logging
import threading
import time
import traceback
from dataclasses import dataclass

from rltrain_service.agents.trainer import run_training
from rltrain_service.db.engine import Database
from rltrain_service.jobs.checkpoint_store import CheckpointStore
from rltrain_service.jobs.queue import (
    Claim,
    LeaseLost,
    finish_job,
    heartbeat,
    load_claimed_job,
    record_resume,
)
from rltrain_service.jobs.status import JobStatus, StopReason
from rltrain_service.settings import Settings
from rltrain_service.spec import JobSpec
from rltrain_service.worker.hooks import JobHooks
from rltrain_service.worker.resume import ResumeSearch, latest_resume_point

log = logging.getLogger("rltrain.worker")


@dataclass(frozen=True)
class Outcome:
    """How an attempt ended: the status it recorded, or None when the lease was lost (nothing recorded)."""

    job_id: str
    status: JobStatus | None
    stop_reason: StopReason | None = None
    error_code: str | None = None


class Heartbeat(threading.Thread):
    """Renews the lease and turns a cancel or pause request, the time limit, a shutdown or a lost lease
    into the stop flag."""

    def __init__(self, db: Database, claim: Claim, settings: Settings, hooks: JobHooks,
                 shutdown: threading.Event, running_seconds: float, time_limit_seconds: float | None):
        super().__init__(daemon=True, name=f"heartbeat-{claim.job_id}")
        self.db, self.claim, self.settings, self.hooks = db, claim, settings, hooks
        self.shutdown = shutdown
        self.finished = threading.Event()
        self.base_seconds = running_seconds  # training time of earlier attempts
        self.time_limit_seconds = time_limit_seconds
        self.started = time.monotonic()

    def running_seconds(self) -> float:
        return self.base_seconds + time.monotonic() - self.started

    def run(self) -> None:
        while not self.finished.wait(self.settings.heartbeat_interval):
            if self.shutdown.is_set():
                self.hooks.request_stop(StopReason.SHUTDOWN)
            try:
                reply = heartbeat(self.db, self.claim, self.settings.lease_seconds, self.running_seconds())
                if reply.cancel_requested:
                    self.hooks.request_stop(StopReason.CANCEL)
                elif reply.pause_requested:
                    self.hooks.request_stop(StopReason.PAUSE)
                if self.time_limit_seconds is not None and self.running_seconds() > self.time_limit_seconds:
                    self.hooks.request_stop(StopReason.TIMEOUT)
            except LeaseLost:
                self.hooks.request_stop(StopReason.LEASE_LOST)
                return
            except Exception:  # a transient database error: try again at the next beat
                log.exception("heartbeat for %s failed", self.claim.job_id)


def _record_resume(db: Database, claim: Claim, last_seq: int, search: ResumeSearch) -> None:
    """What earlier attempts wrote after the resume point is redone by this one: hide it, so the job's
    history reads as one run, and say where this attempt starts (in the job's events and ``last_resume``).
    Without a resume point, it starts from zero."""
    resume = search.point
    last_resume = {"attempt": claim.attempt, "checkpoint_id": resume.checkpoint_id if resume else None,
                   "timestep": resume.timesteps if resume else 0, "corrupt_skipped": search.corrupt,
                   "started_over": resume is None}
    if resume is not None:
        after = resume.event_seq or last_seq
        message = (f"attempt {claim.attempt} resumes from checkpoint {resume.checkpoint_id} "
                   f"at timestep {resume.timesteps}")
    else:
        after = 0
        message = f"attempt {claim.attempt} resumes from the start (no resumable checkpoint)"
        if search.corrupt:
            message = (f"attempt {claim.attempt} starts over from timestep 0: all {search.corrupt} of its "
                       "checkpoints are corrupt")
    level = "warning" if search.corrupt else "info"
    record_resume(db, claim, after, message, last_resume, level=level)


def run_attempt(db: Database, store: CheckpointStore, settings: Settings, claim: Claim,
                shutdown: threading.Event) -> Outcome:
    """Train the claimed job until it ends, stops or loses its lease; record and return the outcome."""
    try:
        return _attempt(db, store, settings, claim, shutdown)
    except LeaseLost:
        return Outcome(claim.job_id, None, StopReason.LEASE_LOST)


def _attempt(db: Database, store: CheckpointStore, settings: Settings, claim: Claim,
             shutdown: threading.Event) -> Outcome:
    job = load_claimed_job(db, claim)
    spec = JobSpec.model_validate(job.spec)
    hooks = JobHooks(db, store, claim, settings.metrics_flush_interval, spec.checkpoint.keep_last, threading.Event())
    search = latest_resume_point(db, store, job.id)
    resume = search.point
    if resume is not None:
        hooks.timesteps, hooks.episodes = resume.timesteps, resume.episodes
    if claim.attempt > 1:
        _record_resume(db, claim, job.last_seq, search)
    beat = Heartbeat(db, claim, settings, hooks, shutdown, job.running_seconds, spec.time_limit_seconds)
    beat.start()
    try:
        result = run_training(spec, hooks, (resume.tensors, resume.metadata) if resume is not None else None)
        hooks.result.update(solved=result.solved, mean_return_last_100=result.mean_return_last_100)
        hooks.timesteps, hooks.episodes = result.timesteps, result.episodes
    except LeaseLost:
        raise
    except Exception as exc:
        if hooks.stop_reason == StopReason.LEASE_LOST:
            raise LeaseLost(claim.job_id) from exc
        message = f"{type(exc).__name__}: {exc}"
        log.error("job %s failed: %s\n%s", claim.job_id, message, traceback.format_exc())
        finish_job(db, store, claim, JobStatus.FAILED, error_code="training_error", error_message=message,
                   progress=hooks.take_progress())
        return Outcome(job.id, JobStatus.FAILED, error_code="training_error")
    finally:
        beat.finished.set()
        beat.join()
    reason = hooks.stop_reason if result.stopped else None
    if reason == StopReason.LEASE_LOST:
        raise LeaseLost(claim.job_id)
    status = JobStatus.SUCCEEDED if reason is None else reason.end_status
    assert status is not None
    error_code = error_message = None
    if reason == StopReason.TIMEOUT:
        error_code = "timeout"
        error_message = f"training ran past its time limit of {spec.time_limit_seconds} s"
    # The last metrics and progress go into the transaction that ends the job. A shutdown hands the job
    # back to the queue (the trainer saved a checkpoint first), and the next worker resumes from it.
    finish_job(db, store, claim, status, error_code=error_code, error_message=error_message,
               progress=hooks.take_progress())
    return Outcome(job.id, status, reason, error_code)
