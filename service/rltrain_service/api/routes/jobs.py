"""Jobs: submit, list, read, cancel, and their metrics."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Header, Query, Request, Response
from pydantic import ValidationError

from rltrain_service.api.deps import DatabaseDep, PrincipalDep, SettingsDep
from rltrain_service.api.inline import read_in_loop, write_in_loop
from rltrain_service.api.openapi import WITH_BODY, errors
from rltrain_service.db.engine import Database
from rltrain_service.db.models import Event
from rltrain_service.errors import describe_pydantic_errors
from rltrain_service.jobs import store
from rltrain_service.jobs.capacity import check_placeable
from rltrain_service.jobs.events import event_public, events_after, metric_public
from rltrain_service.jobs.manifest import cloned_request
from rltrain_service.jobs.resolve import resolve_job
from rltrain_service.jobs.series import read_series
from rltrain_service.jobs.views import job_public
from rltrain_service.schemas import EventsPublic, JobPublic, JobsPublic, MetricsPublic, SeriesPublic
from rltrain_service.settings import Settings
from rltrain_service.spec import JobCreate, JobOverrides

router = APIRouter(prefix="/jobs", tags=["jobs"])

SUPERSEDED_HELP = ("Also the metrics a lost attempt wrote past the checkpoint the job resumed from "
                   "(left out by default, so a resumed job's history reads as one run).")

StatusFilter = Literal["queued", "running", "paused", "succeeded", "failed", "cancelled"]


@router.post("", status_code=201, response_model=JobPublic, responses={**WITH_BODY, **errors(409, 429)})
async def create_job(
    spec: JobCreate, db: DatabaseDep, settings: SettingsDep, principal: PrincipalDep, request: Request,
    response: Response,
    idempotency_key: Annotated[str | None, Header(max_length=200)] = None,
) -> dict[str, Any]:
    """Validate and queue a training job. With an ``Idempotency-Key`` header, a retried request returns
    the job the first one created instead of creating another."""
    # On SQLite all of it runs in the event loop, its write too (api/inline.py): under load each hand-off to
    # a thread, and each SQLite call in one, waited for the loop and the GIL.
    return await _submit(spec, db, settings, principal.user, request, response, idempotency_key)


@router.post("/{job_id}/clone", status_code=201, response_model=JobPublic,
             responses={**WITH_BODY, **errors(404, 409, 429)})
async def clone_job(
    job_id: str, overrides: JobOverrides, db: DatabaseDep, settings: SettingsDep,
    principal: PrincipalDep, request: Request, response: Response,
    idempotency_key: Annotated[str | None, Header(max_length=200)] = None,
) -> dict[str, Any]:
    """A new job from this one's resolved spec, with overrides (any JobCreate field but agent and env):
    ``hyperparameters``, ``env_kwargs``, ``eval`` and ``checkpoint`` merge key by key; without a ``seed``
    the clone keeps the original's, and so trains the same way."""
    original = await read_in_loop(db, store.get_job, db, job_id, principal.user)
    body = cloned_request(original.spec, overrides.model_dump(mode="json", exclude_unset=True))
    try:
        spec = JobCreate.model_validate(body)
    except ValidationError as exc:
        raise describe_pydantic_errors(exc.errors(), []) from None
    return await _submit(spec, db, settings, principal.user, request, response, idempotency_key)


async def _submit(spec: JobCreate, db: Database, settings: Settings, user: str, request: Request,
                  response: Response, idempotency_key: str | None) -> dict[str, Any]:
    if idempotency_key is not None:
        existing = await read_in_loop(db, store.find_idempotent, db, user, idempotency_key, spec)
        if existing is not None:
            response.headers["Location"] = f"/api/v1/jobs/{existing.id}"
            response.headers["Idempotent-Replayed"] = "true"
            return job_public(existing, settings.stale_after_seconds)
    resolved = resolve_job(spec, settings)
    await read_in_loop(db, check_placeable, db, resolved)
    job, created = await write_in_loop(db, store.create_job, db, spec, resolved, owner=user,
                                       idempotency_key=idempotency_key, max_active=settings.max_active_jobs_per_user,
                                       per_minute=settings.max_submissions_per_minute)
    response.headers["Location"] = f"/api/v1/jobs/{job.id}"
    if created:
        request.app.state.on_job_queued()
    else:
        response.headers["Idempotent-Replayed"] = "true"
    return job_public(job, settings.stale_after_seconds)


@router.get("", response_model=JobsPublic)
def list_jobs(
    db: DatabaseDep,
    settings: SettingsDep,
    principal: PrincipalDep,
    status: StatusFilter | None = None,
    agent: Annotated[str | None, Query(max_length=64)] = None,
    env: Annotated[str | None, Query(max_length=64)] = None,
    tag: Annotated[str | None, Query(max_length=64, description="Only jobs with this tag.")] = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    cursor: Annotated[str | None, Query(max_length=200)] = None,
) -> dict[str, Any]:
    """Jobs, newest first; pass ``next_cursor`` back as ``cursor`` for the next page."""
    jobs, next_cursor = store.list_jobs(db, owner=principal.user, status=status, agent=agent, env=env, limit=limit,
                                        cursor=cursor, tag=tag)
    return {"data": [job_public(j, settings.stale_after_seconds) for j in jobs], "next_cursor": next_cursor}


@router.get("/{job_id}", response_model=JobPublic, responses=errors(404))
async def get_job(job_id: str, db: DatabaseDep, settings: SettingsDep, principal: PrincipalDep) -> dict[str, Any]:
    # The most frequent request (every client's polling): read in the event loop (api/inline.py).
    job = await read_in_loop(db, store.read_job, db, job_id, principal.user)
    return job_public(job, settings.stale_after_seconds)


@router.post("/{job_id}/cancel", status_code=202, response_model=JobPublic, responses=errors(404, 409))
def cancel_job(job_id: str, db: DatabaseDep, settings: SettingsDep, principal: PrincipalDep) -> dict[str, Any]:
    """Cancel a job: a queued or paused one at once, a running one within about a second (at once when its
    worker is gone: ``stale_since`` is set). A finished one: 409."""
    return job_public(store.request_cancel(db, job_id, principal.user, settings.stale_after_seconds),
                      settings.stale_after_seconds)


@router.post("/{job_id}/pause", status_code=202, response_model=JobPublic, responses=errors(404, 409))
def pause_job(job_id: str, db: DatabaseDep, settings: SettingsDep, principal: PrincipalDep) -> dict[str, Any]:
    """Pause a job: a queued one at once; a running one checkpoints and stops within about a second."""
    return job_public(store.request_pause(db, job_id, principal.user), settings.stale_after_seconds)


@router.post("/{job_id}/resume", status_code=202, response_model=JobPublic, responses=errors(404, 409))
def resume_job(job_id: str, db: DatabaseDep, settings: SettingsDep, principal: PrincipalDep,
               request: Request) -> dict[str, Any]:
    """Put a paused job back in the queue; it continues from its checkpoint."""
    job = store.resume(db, job_id, principal.user)
    request.app.state.on_job_queued()
    return job_public(job, settings.stale_after_seconds)


@router.get("/{job_id}/metrics", response_model=MetricsPublic, responses=errors(404))
def get_metrics(
    job_id: str,
    db: DatabaseDep,
    principal: PrincipalDep,
    after: Annotated[int, Query(ge=0, le=2**62)] = 0,
    limit: Annotated[int, Query(ge=1, le=5000)] = 1000,
    kind: Literal["episode", "train", "eval"] | None = None,
    include_superseded: Annotated[bool, Query(description=SUPERSEDED_HELP)] = False,
) -> dict[str, Any]:
    """Metrics with ``seq`` greater than ``after``; continue from ``next_after`` until it is null."""
    store.get_job(db, job_id, principal.user)
    with db.read() as session:
        events = events_after(session, job_id, after, limit + 1, type_="metric", kind=kind,
                              include_superseded=include_superseded)
    return _page(events, limit, metric_public)


@router.get("/{job_id}/series", response_model=SeriesPublic, responses=errors(404))
def get_series(
    job_id: str,
    db: DatabaseDep,
    principal: PrincipalDep,
    metric: Annotated[str, Query(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_.\-/]+$",
                                 description="A value name: return, eval_return_mean, pg_loss, ...")],
    kind: Literal["episode", "train", "eval"] = "episode",
    max_points: Annotated[int, Query(ge=2, le=10_000)] = 2000,
) -> dict[str, Any]:
    """One metric of the job for a chart: every point, or, past ``max_points``, that many buckets of
    consecutive points, each with its mean, min and max. Read it once, then follow the events WebSocket
    from ``last_seq`` for the points that come next."""
    store.get_job(db, job_id, principal.user)
    series = read_series(db, job_id, kind, metric, max_points)
    return {"kind": kind, "metric": metric, **dataclasses.asdict(series), "downsampled": series.downsampled}


@router.get("/{job_id}/events", response_model=EventsPublic, responses=errors(404))
def get_events(
    job_id: str,
    db: DatabaseDep,
    principal: PrincipalDep,
    after: Annotated[int, Query(ge=0, le=2**62)] = 0,
    limit: Annotated[int, Query(ge=1, le=5000)] = 1000,
    type: Annotated[Literal["status", "metric", "checkpoint", "log"] | None,
                    Query(description="Only events of this type.")] = None,
    include_superseded: Annotated[bool, Query(description=SUPERSEDED_HELP)] = False,
) -> dict[str, Any]:
    """The stored events (status, metric, checkpoint, log) with ``seq`` greater than ``after``, as the
    events WebSocket sends them, without following; continue from ``next_after`` until it is null."""
    store.get_job(db, job_id, principal.user)
    with db.read() as session:
        events = events_after(session, job_id, after, limit + 1, type_=type, include_superseded=include_superseded)
    return _page(events, limit, event_public)


def _page(events: list[Event], limit: int, public: Callable[[Event], dict[str, Any]]) -> dict[str, Any]:
    """One page of a listing read with ``limit + 1`` rows: the rest starts after ``next_after``."""
    page = events[:limit]
    return {"data": [public(e) for e in page], "next_after": page[-1].seq if len(events) > limit else None}
