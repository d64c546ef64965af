"""The job state machine, in one place.

    queued ──claim──> running ──> succeeded | failed | cancelled
      │ ▲                │ └──release (shutdown, lost lease)──> queued
      │ └──resume── paused <──pause (checkpointed)──┘
      └──pause──> paused ──cancel──> cancelled
      └──cancel──> cancelled
"""

from __future__ import annotations

from enum import StrEnum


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


class IllegalTransition(Exception):
    def __init__(self, current: str, new: str):
        super().__init__(f"a {current} job cannot become {new}")
        self.current = current
        self.new = new


def check_transition(current: str, new: JobStatus) -> None:
    """Refuse a move the state machine does not allow."""
    if new not in ALLOWED_TRANSITIONS[JobStatus(current)]:
        raise IllegalTransition(current, new)
