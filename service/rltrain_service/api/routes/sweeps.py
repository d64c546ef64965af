"""Sweeps: a hyperparameter search whose trials are groups of seeds, run by the API's sweep scheduler."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Header, Query, Request, Response

from rltrain_service.api.deps import DatabaseDep, PrincipalDep, SettingsDep
from rltrain_service.api.openapi import WITH_BODY, errors
from rltrain_service.errors import ValidationFailed
from rltrain_service.groups.resolve import resolve_group
from rltrain_service.jobs.capacity import check_placeable
from rltrain_service.schemas import SweepPublic, SweepsPublic
from rltrain_service.spec import SweepCreate
from rltrain_service.sweeps import store
from rltrain_service.sweeps.space import check_sweep
from rltrain_service.sweeps.view import sweep_public

router = APIRouter(prefix="/sweeps", tags=["sweeps"])


@router.post("", status_code=201, response_model=SweepPublic, responses={**WITH_BODY, **errors(409, 429)})
def create_sweep(body: SweepCreate, db: DatabaseDep, settings: SettingsDep, principal: PrincipalDep,
                 request: Request, response: Response,
                 idempotency_key: Annotated[str | None, Header(max_length=200)] = None) -> dict[str, Any]:
    """Start a sweep: the space is checked against the agent's hyperparameters first (422 naming the
    field), then trials start, at most ``max_concurrent`` at a time, each a group of ``seeds``."""
    specs = resolve_group(body.group_request(), settings)  # the seeds and the job, as each trial will submit them
    check_placeable(db, specs[0], ["job"])
    check_sweep(body, settings)
    seeds = len(body.seeds) if body.seeds is not None else body.n_seeds or 0
    if body.max_concurrent * seeds > settings.max_active_jobs_per_user:
        raise ValidationFailed.at(["max_concurrent"], f"{body.max_concurrent} trials of {seeds} seeds at once pass "
                                                      f"the limit of {settings.max_active_jobs_per_user} active jobs "
                                                      "per user")
    sweep, created = store.create_sweep(db, body, principal.user, idempotency_key,
                                        per_minute=settings.max_submissions_per_minute)
    response.headers["Location"] = f"/api/v1/sweeps/{sweep.id}"
    if not created:
        response.headers["Idempotent-Replayed"] = "true"
        return sweep_public(sweep, store.sweep_trials(db, sweep.id))
    request.app.state.sweep_runner.wake()
    return sweep_public(sweep, [])


@router.get("", response_model=SweepsPublic)
def list_sweeps(db: DatabaseDep, principal: PrincipalDep, limit: Annotated[int, Query(ge=1, le=200)] = 50,
                cursor: Annotated[str | None, Query(max_length=200)] = None) -> dict[str, Any]:
    """Sweeps, newest first."""
    sweeps, next_cursor = store.list_sweeps(db, principal.user, limit, cursor)
    return {"data": [sweep_public(s, store.sweep_trials(db, s.id)) for s in sweeps], "next_cursor": next_cursor}


@router.get("/{sweep_id}", response_model=SweepPublic, responses=errors(404))
def get_sweep(sweep_id: str, db: DatabaseDep, principal: PrincipalDep) -> dict[str, Any]:
    """The sweep's trials ranked by objective with their hyperparameters, the best so far and its group."""
    sweep = store.get_sweep(db, sweep_id, principal.user)
    return sweep_public(sweep, store.sweep_trials(db, sweep_id))


@router.post("/{sweep_id}/cancel", status_code=202, response_model=SweepPublic, responses=errors(404, 409))
def cancel_sweep(sweep_id: str, db: DatabaseDep, settings: SettingsDep, principal: PrincipalDep) -> dict[str, Any]:
    """Stop the sweep: no new trials; the running trials' jobs are cancelled."""
    sweep = store.cancel_sweep(db, sweep_id, principal.user, settings.stale_after_seconds)
    return sweep_public(sweep, store.sweep_trials(db, sweep_id))
