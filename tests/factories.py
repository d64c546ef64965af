"""Building valid job specs for tests."""

from __future__ import annotations

import time
from collections.abc import Callable
from datetime import datetime, timedelta
from typing import Any, TypeVar

from rltrain_service.db.engine import Database
from rltrain_service.db.models import Job
from rltrain_service.jobs.resolve import resolve_job
from rltrain_service.jobs.status import JobStatus
from rltrain_service.jobs.store import create_job, get_job
from rltrain_service.settings import Settings
from rltrain_service.spec import CheckpointConfig, EvalConfig, JobCreate, JobSpec

T = TypeVar("T")


def gridworld_spec(**overrides: Any) -> dict[str, Any]:
    spec = {"agent": "q_learning", "env": "GridWorld-v0", "total_episodes": 50, "seed": 0}
    spec.update(overrides)
    return spec


def add_job(db: Database, owner: str = "local", **overrides: Any):
    spec = JobCreate.model_validate(gridworld_spec(**overrides))
    return create_job(db, spec, resolve_job(spec, Settings()), owner=owner)[0]


def set_columns(db: Database, job_id: str, **values: Any) -> None:
    """Write job columns directly, to put a job in a state the API shows."""
    with db.write() as session:
        job = session.query(Job).filter_by(id=job_id).one()
        for name, value in values.items():
            setattr(job, name, value)


def job_states(now: datetime) -> dict[str, dict[str, Any]]:
    """Column values for each state a job's public view tells apart (``set_columns``), by name."""
    return {
        "queued": {},
        "running, heartbeating": {"status": "running", "started_at": now - timedelta(seconds=5), "attempts": 1,
                                  "heartbeat_at": now + timedelta(hours=1), "progress_timesteps": 1200,
                                  "progress_episodes": 7, "progress_updated_at": now, "steps_per_second": 120.5},
        "running, its worker gone": {"status": "running", "started_at": now - timedelta(seconds=90),
                                     "heartbeat_at": now - timedelta(seconds=60), "cancel_requested": True},
        "succeeded": {"status": "succeeded", "started_at": now - timedelta(seconds=9), "finished_at": now,
                      "last_eval_return": 0.9, "best_eval_return": 0.97, "solved": True,
                      "mean_return_last_100": 0.5, "running_seconds": 8.75,
                      "runtime": {"versions": {"rltrain": "9.9.9", "torch": "x"}, "device": "cpu",
                                  "packed_with": ["job_a"], "executor": "ray",
                                  "node": {"node_id": "n1", "host": "h", "pid": 7}}},
        "failed": {"status": "failed", "error_code": "training_error", "error_message": "it broke \u2014 \u00e9",
                   "finished_at": now},
        "paused, resumed once": {"status": "paused", "pause_requested": True,
                                 "last_resume": {"attempt": 2, "checkpoint_id": "ckpt_3", "timestep": 40,
                                                 "corrupt_skipped": 1, "started_over": False},
                                 "queued_reason": "waiting for a node with 1 GPU"},
    }


def wait_until_succeeded(db: Database, job_id: str, timeout: float, what: str) -> None:
    """Poll the job until it has succeeded; fail the test with ``what`` after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while get_job(db, job_id).status != JobStatus.SUCCEEDED:
        assert time.monotonic() < deadline, what
        time.sleep(0.05)


def training_spec(agent: str, env: str, hyperparameters: dict[str, Any], *, seed: int = 0,
                  env_kwargs: dict[str, Any] | None = None, eval_every: int | None = 5000, eval_episodes: int = 10,
                  checkpoint_every: int | None = None, checkpoint_every_seconds: float | None = None,
                  **options: Any) -> JobSpec:
    """A JobSpec for driving ``run_training`` directly: evaluations every 5000 steps and no periodic
    checkpoints unless asked otherwise."""
    return JobSpec(agent=agent, env=env, env_kwargs=env_kwargs or {}, hyperparameters=hyperparameters, seed=seed,
                   eval=EvalConfig(every_timesteps=eval_every, episodes=eval_episodes),
                   checkpoint=CheckpointConfig(every_timesteps=checkpoint_every,
                                               every_seconds=checkpoint_every_seconds), **options)


def wait_until(predicate: Callable[[], T], timeout: float = 120.0, what: str = "the condition",
               interval: float = 0.05) -> T:
    """Poll ``predicate`` until it returns something true, and return that; fail after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while not (result := predicate()):
        assert time.monotonic() < deadline, f"{what} did not hold within {timeout} s"
        time.sleep(interval)
    return result
