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
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from sqlalchemy.exc import SQLAlchemyError

from rltrain_service.agents.base import WORKER_BASELINE_BYTES, TrainingResult, jobs_memory_bytes
from rltrain_service.agents.device import DeviceUnavailable
from rltrain_service.agents.trainer import job_device, run_packed_training, run_training, runtime
from rltrain_service.db.engine import Database
from rltrain_service.db.faults import is_transient, public_reason, retry_transient
from rltrain_service.jobs.checkpoint_store import CheckpointStore
from rltrain_service.jobs.events import NewEvent
from rltrain_service.jobs.queue import (
    Claim,
    LeaseLost,
    claim_more_of_group,
    finish_job,
    heartbeat,
    load_claimed_job,
    new_write_id,
    record_resume,
    record_runtime,
)
from rltrain_service.jobs.resolve import estimate_job
from rltrain_service.jobs.status import JobStatus, StopReason
from rltrain_service.settings import Settings
from rltrain_service.spec import JobSpec
from rltrain_service.worker.hooks import JobHooks
from rltrain_service.worker.memory import is_out_of_memory, memory_limit
from rltrain_service.worker.resume import ResumeSearch, latest_resume_point

log = logging.getLogger("rltrain.worker")

T = TypeVar("T")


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
            except Exception as exc:  # a transient database fault: try again at the next beat
                if is_transient(exc):
                    log.warning("heartbeat for %s failed: %s", self.claim.job_id, public_reason(exc))
                else:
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
                shutdown: threading.Event, limit_memory: bool = False) -> Outcome:
    """Train the claimed job until it ends, stops or loses its lease; record and return the outcome.

    A transient database fault (db/faults.py) never fails the job: each write is retried for up to a
    lease, and then the job goes back to the queue, to resume from its newest intact checkpoint once the
    fault clears (or, when even that write cannot be made, when its lease expires). With ``limit_memory``
    (a worker process), training runs under the job's memory limit (worker/memory.py).
    """
    return _guarded(db, store, settings, claim, shutdown,
                    lambda: _attempt(db, store, settings, claim, shutdown, limit_memory))


def _guarded(db: Database, store: CheckpointStore, settings: Settings, claim: Claim, shutdown: threading.Event,
             work: Callable[[], Outcome]) -> Outcome:
    """``work``'s outcome; a lost lease records nothing, and a transient fault hands the job back."""
    try:
        return work()
    except LeaseLost:
        return Outcome(claim.job_id, None, StopReason.LEASE_LOST)
    except Exception as exc:
        if not is_transient(exc):
            raise
        return _hand_back(db, store, settings, claim, shutdown, exc)


def _retrying(settings: Settings, what: str, operation: Callable[[], T], stop: threading.Event | None = None) -> T:
    return retry_transient(operation, what=what, budget_seconds=settings.lease_seconds, stop=stop)


@dataclass
class _Started:
    """A claimed job loaded, its resume point found, its heartbeat running: ready to train."""

    claim: Claim
    spec: JobSpec
    hooks: JobHooks
    resume: tuple[dict[str, Any], dict[str, Any]] | None
    beat: Heartbeat
    worker_id: str | None = None
    group_id: str | None = None

    def stop_heartbeat(self) -> None:
        self.beat.finished.set()
        self.beat.join()


def _start(db: Database, store: CheckpointStore, settings: Settings, claim: Claim,
           shutdown: threading.Event) -> _Started:
    job = _retrying(settings, f"job {claim.job_id}: loading it", lambda: load_claimed_job(db, claim))
    spec = JobSpec.model_validate(job.spec)
    hooks = JobHooks(db, store, claim, settings.metrics_flush_interval, spec.checkpoint.keep_last, threading.Event(),
                     retry_seconds=settings.lease_seconds)
    search = _retrying(settings, f"job {claim.job_id}: finding its checkpoint",
                       lambda: latest_resume_point(db, store, job.id))
    resume = search.point
    if resume is not None:
        hooks.timesteps, hooks.episodes = resume.timesteps, resume.episodes
    if claim.attempt > 1:
        _retrying(settings, f"job {claim.job_id}: recording its resume",
                  lambda: _record_resume(db, claim, job.last_seq, search))
    beat = Heartbeat(db, claim, settings, hooks, shutdown, job.running_seconds, spec.time_limit_seconds)
    beat.start()
    return _Started(claim, spec, hooks, (resume.tensors, resume.metadata) if resume is not None else None, beat,
                    job.worker_id, job.group_id)


def _memory_extra(settings: Settings, specs: list[JobSpec]) -> int:
    """What a worker process may map beyond its baseline while it trains these jobs."""
    need = jobs_memory_bytes(max(estimate_job(spec).memory_bytes, spec.resources.memory or 0) for spec in specs)
    return need - WORKER_BASELINE_BYTES + settings.job_memory_headroom_bytes


def _attempt(db: Database, store: CheckpointStore, settings: Settings, claim: Claim,
             shutdown: threading.Event, limit_memory: bool) -> Outcome:
    started = _start(db, store, settings, claim, shutdown)
    limit: int | None = None
    try:
        device = job_device(started.spec)
        if device.type != "cpu":  # the claim recorded this process's default, the CPU
            _retrying(settings, f"job {claim.job_id}: recording its device",
                      lambda: record_runtime(db, claim, {"device": str(device)}))
        with memory_limit(_memory_extra(settings, [started.spec]) if limit_memory else None) as limit:
            result = run_training(started.spec, started.hooks, started.resume)
    except LeaseLost:
        raise
    except Exception as exc:
        return _failed(db, store, settings, started, exc, limit)
    finally:
        started.stop_heartbeat()
    return _ended(db, store, settings, started, result)


def run_packed_attempt(db: Database, store: CheckpointStore, settings: Settings, claims: list[Claim],
                       shutdown: threading.Event, limit_memory: bool = False) -> list[Outcome]:
    """``run_attempt`` for jobs of one packed group, trained together (``agents/packed.py``): each job is
    started, resumed, heartbeated and recorded as itself, and each ends (its status written) as soon as
    its own run does, while the others train on; its place goes to the group's next queued job, claimed
    then (``claims`` grows by those). An error of the training itself fails every job still training; a
    transient fault hands each of them back."""
    claims = list(claims)
    outcomes: dict[str, Outcome] = {}
    started: list[_Started] = []
    ended: set[int] = set()

    def finished(i: int, result: TrainingResult) -> None:
        run = started[i]
        ended.add(i)
        run.stop_heartbeat()
        outcomes[run.claim.job_id] = _guarded(db, store, settings, run.claim, shutdown,
                                              lambda: _ended(db, store, settings, run, result))

    def start_all(batch: list[Claim]) -> list[_Started]:
        fresh: list[_Started] = []
        for claim in batch:
            def start(claim: Claim = claim) -> Outcome:
                fresh.append(_start(db, store, settings, claim, shutdown))
                return Outcome(claim.job_id, JobStatus.RUNNING)
            outcome = _guarded(db, store, settings, claim, shutdown, start)
            if outcome.status != JobStatus.RUNNING:  # its lease was lost, or a fault handed it back
                outcomes[claim.job_id] = outcome
        started.extend(fresh)
        return fresh

    def more(n: int) -> list[Any]:  # (spec, hooks, resume point) of each job claimed
        """The group's next queued jobs for the places that finished seeds left (none during a shutdown)."""
        lead = started[0]
        if shutdown.is_set() or lead.group_id is None or lead.worker_id is None:
            return []
        partners = [run.claim.job_id for i, run in enumerate(started) if i not in ended]
        try:
            batch = claim_more_of_group(db, lead.group_id, n, lead.worker_id, settings.lease_seconds, runtime(),
                                        partners)
        except Exception as exc:  # a passing fault: the pack trains on without them, and they stay queued
            if not is_transient(exc):
                raise
            log.warning("could not claim more of group %s: %s", lead.group_id, public_reason(exc))
            return []
        claims.extend(batch)
        return [(run.spec, run.hooks, run.resume) for run in start_all(batch)]

    limit: int | None = None
    try:
        start_all(list(claims))
        if started:
            extra = _memory_extra(settings, [run.spec for run in started]) if limit_memory else None
            with memory_limit(extra) as limit:
                run_packed_training([run.spec for run in started], [run.hooks for run in started],
                                    [run.resume for run in started], finished, more)
    except Exception as exc:
        for i, run in enumerate(started):
            if i not in ended:
                def fail(run: _Started = run, error: Exception = exc) -> Outcome:
                    if isinstance(error, LeaseLost):
                        raise error
                    return _failed(db, store, settings, run, error, limit)
                outcomes[run.claim.job_id] = _guarded(db, store, settings, run.claim, shutdown, fail)
        if len(outcomes) < len(claims):  # a job could not even be started: its lease will requeue it
            raise
    finally:
        for run in started:
            run.stop_heartbeat()
    return [outcomes[claim.job_id] for claim in claims]


def _failed(db: Database, store: CheckpointStore, settings: Settings, started: _Started, exc: Exception,
            limit: int | None) -> Outcome:
    """Record a training that raised: failed, with a public message; a lost lease or a transient fault
    is raised for the caller to handle."""
    claim, hooks = started.claim, started.hooks
    if hooks.stop_reason == StopReason.LEASE_LOST:
        raise LeaseLost(claim.job_id) from exc
    if is_transient(exc):
        raise exc
    # An error of the training itself, or a write the database refuses for good: the job fails,
    # with a message that holds no SQL, parameters or paths of the service.
    code = "storage_error" if isinstance(exc, SQLAlchemyError) else "training_error"
    message = public_reason(exc)
    if isinstance(exc, DeviceUnavailable):
        code, message = "device_unavailable", str(exc)
    if is_out_of_memory(exc):
        code = "memory_limit"
        within = f" of {limit / 2**30:.2f} GiB mapped" if limit is not None else ""
        message = (f"the job ran out of memory: it went past its worker's memory limit{within} (its estimate "
                   f"plus job_memory_headroom_bytes); use a smaller buffer, rollout or networks")
    log.error("job %s failed (%s): %s\n%s", claim.job_id, code, message,
              "".join(traceback.format_exception(exc)))
    progress = hooks.take_progress()
    _retrying(settings, f"job {claim.job_id}: recording its failure", lambda: finish_job(
        db, store, claim, JobStatus.FAILED, error_code=code, error_message=message, progress=progress,
        write_id=progress.write_id))
    return Outcome(claim.job_id, JobStatus.FAILED, error_code=code)


def _ended(db: Database, store: CheckpointStore, settings: Settings, started: _Started,
           result: TrainingResult) -> Outcome:
    """Record a training that returned: succeeded, or how its stop request ended it."""
    claim, hooks, spec = started.claim, started.hooks, started.spec
    hooks.result.update(solved=result.solved, mean_return_last_100=result.mean_return_last_100)
    hooks.timesteps, hooks.episodes = result.timesteps, result.episodes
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
    progress = hooks.take_progress()
    _retrying(settings, f"job {claim.job_id}: recording its end", lambda: finish_job(
        db, store, claim, status, error_code=error_code, error_message=error_message, progress=progress,
        write_id=progress.write_id))
    return Outcome(claim.job_id, status, reason, error_code)


def _hand_back(db: Database, store: CheckpointStore, settings: Settings, claim: Claim,
               shutdown: threading.Event, fault: Exception) -> Outcome:
    """Give the job back to the queue after a transient fault outlasted the retries; when that write fails
    too, leave it to its lease (it shows ``stale_since`` meanwhile, and is requeued when the lease ends)."""
    reason = public_reason(fault)
    log.warning("job %s: %s; handing it back to the queue", claim.job_id, reason)
    note = NewEvent("log", {"level": "warning", "message": f"attempt {claim.attempt} stopped: {reason}; "
                                                          "the job goes back to the queue"})
    write_id = new_write_id()
    try:
        _retrying(settings, f"job {claim.job_id}: handing it back", lambda: finish_job(
            db, store, claim, JobStatus.QUEUED, events_before=[note], write_id=write_id),
            stop=shutdown)
    except LeaseLost:
        return Outcome(claim.job_id, None, StopReason.LEASE_LOST)
    except Exception as exc:
        if not is_transient(exc):
            raise
        log.warning("job %s: could not hand it back (%s); its lease will", claim.job_id, public_reason(exc))
        return Outcome(claim.job_id, None, error_code="database_unavailable")
    return Outcome(claim.job_id, JobStatus.QUEUED, error_code="database_unavailable")
