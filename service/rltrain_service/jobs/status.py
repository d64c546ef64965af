"""The job state machine, in one place, and the one function that changes a job's status.

    queued ──claim──> running ──> succeeded | failed | cancelled
      │ ▲                │ └──release (shutdown, lost lease)──> queued
      │ └──resume── paused <──pause (checkpointed)──┘
      └──pause──> paused ──cancel──> cancelled
      └──cancel──> cancelled
"""

from __future__ import annotations

from collections.abc import Sequence
from enum import StrEnum

from sqlalchemy.orm import Session

from rltrain_service.db.models import Job, utcnow
from rltrain_service.jobs.events import NewEvent, append_events
from rltrain_service.jobs.views import status_event_data


class JobStatus(StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"
    PAUSED = "paused"

    def is_terminal(self) -> bool:
        return self in TERMINAL


TERMINAL = frozenset({JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED})

ALLOWED_TRANSITIONS: dict[JobStatus, frozenset[JobStatus]] = {
    JobStatus.QUEUED: frozenset({JobStatus.RUNNING, JobStatus.CANCELLED, JobStatus.PAUSED}),
    JobStatus.RUNNING: frozenset(
        {JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED, JobStatus.QUEUED, JobStatus.PAUSED}
    ),
    JobStatus.PAUSED: frozenset({JobStatus.QUEUED, JobStatus.CANCELLED}),
    JobStatus.SUCCEEDED: frozenset(),
    JobStatus.FAILED: frozenset(),
    JobStatus.CANCELLED: frozenset(),
}


#: Why a job was cancelled when not by its owner (``jobs.cancel_reason``): the cancelled job's error.
CANCEL_REASONS = {"pruned": "cancelled by its sweep: the trial did worse than the median of the finished trials"}


class IllegalTransition(Exception):
    def __init__(self, current: str, new: str):
        super().__init__(f"a {current} job cannot become {new}")
        self.current = current
        self.new = new


def check_transition(current: str, new: JobStatus) -> None:
    """Refuse a move the state machine does not allow."""
    if new not in ALLOWED_TRANSITIONS[JobStatus(current)]:
        raise IllegalTransition(current, new)


class StopReason(StrEnum):
    """Why a running job's training was asked to stop before its budget was spent."""

    CANCEL = "cancel"  # the owner cancelled it
    PAUSE = "pause"  # the owner paused it: checkpoint, then stop
    TIMEOUT = "timeout"  # it ran past time_limit_seconds
    SHUTDOWN = "shutdown"  # its worker is stopping: checkpoint, then back to the queue
    LEASE_LOST = "lease_lost"  # another worker owns it now: write nothing more

    @property
    def checkpoints_first(self) -> bool:
        """Whether training saves a resumable checkpoint before it stops."""
        return self in (StopReason.PAUSE, StopReason.SHUTDOWN)

    @property
    def end_status(self) -> JobStatus | None:
        """The status a stopped job moves to; None for a lost lease (the job is not this worker's)."""
        return _END_STATUS[self]


_END_STATUS: dict[StopReason, JobStatus | None] = {
    StopReason.CANCEL: JobStatus.CANCELLED,
    StopReason.PAUSE: JobStatus.PAUSED,
    StopReason.TIMEOUT: JobStatus.FAILED,
    StopReason.SHUTDOWN: JobStatus.QUEUED,
    StopReason.LEASE_LOST: None,
}


def change_status(session: Session, job: Job, new: JobStatus, *, error_code: str | None = None,
                  error_message: str | None = None, events_before: Sequence[NewEvent] = ()) -> None:
    """Move ``job`` (a row loaded for update in ``session``) to ``new``, with every side effect of that
    move, and append the status event (after ``events_before``). The only writer of ``jobs.status``.

    Leaving ``running`` releases the lease; entering or leaving ``paused`` clears the pause request
    (it has landed, or a resume called it off); a terminal status records when and, for ``failed``,
    why. A claim sets the lease fields itself before calling this.
    """
    check_transition(job.status, new)
    old = JobStatus(job.status)
    job.status = new
    if old == JobStatus.RUNNING:
        job.lease_token = None
        job.lease_expires_at = None
        job.worker_id = None
    if new == JobStatus.PAUSED or old == JobStatus.PAUSED:
        job.pause_requested = False
    if new == JobStatus.CANCELLED and error_code is None and job.cancel_reason:
        error_code, error_message = job.cancel_reason, CANCEL_REASONS.get(job.cancel_reason, job.cancel_reason)
    if new.is_terminal():
        job.finished_at = utcnow()
        job.error_code = error_code
        job.error_message = error_message[:4000] if error_message else None
    session.flush()
    append_events(session, job.id, [*events_before, NewEvent("status", status_event_data(job))])
