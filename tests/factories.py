"""Building valid job specs for tests."""

from __future__ import annotations

import time
from typing import Any

from rltrain_service.db.engine import Database
from rltrain_service.jobs.spec import resolve_job
from rltrain_service.jobs.status import JobStatus
from rltrain_service.jobs.store import create_job, get_job
from rltrain_service.schemas import JobCreate
from rltrain_service.settings import Settings


def gridworld_spec(**overrides: Any) -> dict[str, Any]:
    spec = {"agent": "q_learning", "env": "GridWorld-v0", "total_episodes": 50, "seed": 0}
    spec.update(overrides)
    return spec


def add_job(db: Database, **overrides: Any):
    spec = JobCreate.model_validate(gridworld_spec(**overrides))
    return create_job(db, spec, resolve_job(spec, Settings()))[0]


def wait_until_succeeded(db: Database, job_id: str, timeout: float, what: str) -> None:
    """Poll the job until it has succeeded; fail the test with ``what`` after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while get_job(db, job_id).status != JobStatus.SUCCEEDED:
        assert time.monotonic() < deadline, what
        time.sleep(0.05)
