"""How stored rows look from outside: the JobPublic and CheckpointPublic dictionaries."""

from __future__ import annotations

from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import Row

from rltrain_service.db.models import Checkpoint, Job, utcnow
from rltrain_service.jobs.manifest import job_manifest

#: The columns ``job_public`` reads (and ``owner``, to check whose it is): what ``store.read_job`` selects,
#: so the hottest read (GET /jobs/{id}) gets a Core row with these as attributes instead of an ORM object.
JOB_PUBLIC_COLUMNS = (
    "id", "owner", "spec", "status", "created_at", "started_at", "finished_at", "attempts", "cancel_requested",
    "pause_requested", "running_seconds", "progress_timesteps", "progress_episodes", "steps_per_second",
    "progress_updated_at", "heartbeat_at", "last_eval_return", "best_eval_return", "solved",
    "mean_return_last_100", "error_code", "error_message", "last_resume", "group_id", "queued_reason", "runtime",
)

#: A stored job as the views read it: the ORM object, or a row of ``JOB_PUBLIC_COLUMNS``.
StoredJob = Job | Row[Any]


def job_progress(job: StoredJob) -> dict[str, Any]:
    total_timesteps, total_episodes = job.spec.get("total_timesteps"), job.spec.get("total_episodes")
    fractions = []
    if total_timesteps:
        fractions.append(job.progress_timesteps / total_timesteps)
    if total_episodes:
        fractions.append(job.progress_episodes / total_episodes)
    fraction = min(max(fractions, default=0.0), 1.0)
    if job.status == "succeeded":
        fraction = 1.0
    eta = None
    running = job.status == "running"
    if running and total_timesteps and job.steps_per_second:
        eta = max(total_timesteps - job.progress_timesteps, 0) / job.steps_per_second
    elif running and job.started_at and job.progress_updated_at and fraction > 0:
        elapsed = (job.progress_updated_at - job.started_at).total_seconds()
        eta = elapsed * (1 - fraction) / fraction
    return {
        "timesteps": job.progress_timesteps,
        "episodes": job.progress_episodes,
        "fraction": fraction,
        "steps_per_second": job.steps_per_second,
        "eta_seconds": eta,
    }


def job_error(job: StoredJob) -> dict[str, str] | None:
    if job.error_code is None:
        return None
    return {"code": job.error_code, "message": job.error_message or ""}


def stale_since(job: StoredJob, stale_after_seconds: float) -> datetime | None:
    """When a running job's worker last heartbeated, if that is so long ago that it counts as gone (the
    lease has not expired yet, so no other worker has taken the job over); otherwise None."""
    if job.status != "running" or job.heartbeat_at is None:
        return None
    return job.heartbeat_at if utcnow() - job.heartbeat_at > timedelta(seconds=stale_after_seconds) else None


def job_public(job: StoredJob, stale_after_seconds: float) -> dict[str, Any]:
    """The JobPublic of a stored job (an ORM object, or a row of ``JOB_PUBLIC_COLUMNS``): its spec as
    stored, then its state."""
    return {
        **job.spec,
        "id": job.id,
        "status": job.status,
        "created_at": job.created_at,
        "started_at": job.started_at,
        "finished_at": job.finished_at,
        "attempts": job.attempts,
        "cancel_requested": job.cancel_requested,
        "pause_requested": job.pause_requested,
        "running_seconds": job.running_seconds,
        "progress": job_progress(job),
        "result": {
            "last_eval_return": job.last_eval_return,
            "best_eval_return": job.best_eval_return,
            "solved": job.solved,
            "mean_return_last_100": job.mean_return_last_100,
        },
        "error": job_error(job),
        "stale_since": stale_since(job, stale_after_seconds),
        "last_resume": job.last_resume,
        "group_id": job.group_id,
        "queued_reason": job.queued_reason,
        "manifest": job_manifest(job.spec, job.runtime),
    }


def status_event_data(job: Job) -> dict[str, Any]:
    return {"status": job.status, "error": job_error(job), "attempts": job.attempts, "progress": job_progress(job)}


def checkpoint_public(checkpoint: Checkpoint) -> dict[str, Any]:
    return {
        "id": checkpoint.id,
        "timestep": checkpoint.timestep,
        "episode": checkpoint.episode,
        "kind": checkpoint.kind,
        "eval_return": checkpoint.eval_return,
        "sha256": checkpoint.sha256,
        "size_bytes": checkpoint.size_bytes,
        "created_at": checkpoint.created_at,
    }
