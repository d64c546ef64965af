"""Groups: one job spec trained once per seed; their status, and statistics over the seeds."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Header, Query, Request, Response

from rltrain_service.api.deps import DatabaseDep, PrincipalDep, SettingsDep
from rltrain_service.api.openapi import WITH_BODY, errors
from rltrain_service.groups import store
from rltrain_service.groups.resolve import resolve_group
from rltrain_service.groups.view import group_public, metric_names, with_statistics
from rltrain_service.jobs.capacity import check_placeable
from rltrain_service.schemas import GroupPublic, GroupsPublic
from rltrain_service.spec import GroupCreate

router = APIRouter(prefix="/groups", tags=["groups"])

MetricKind = Literal["episode", "train", "eval"]


@router.post("", status_code=201, response_model=GroupPublic, responses={**WITH_BODY, **errors(409, 429)})
def create_group(
    body: GroupCreate, db: DatabaseDep, settings: SettingsDep, principal: PrincipalDep, request: Request,
    response: Response, idempotency_key: Annotated[str | None, Header(max_length=200)] = None,
) -> dict[str, Any]:
    """Queue one job per seed of one spec, all or nothing. The jobs count against the per-user active-job
    limit one by one; the request is one submission against the per-minute budget."""
    specs = resolve_group(body, settings)
    check_placeable(db, specs[0], ["job"])
    group, jobs, created = store.create_group(db, body, specs, owner=principal.user, idempotency_key=idempotency_key,
                                              max_active=settings.max_active_jobs_per_user,
                                              per_minute=settings.max_submissions_per_minute)
    response.headers["Location"] = f"/api/v1/groups/{group.id}"
    if created:
        request.app.state.on_job_queued()
    else:
        response.headers["Idempotent-Replayed"] = "true"
    return group_public(group, jobs)


@router.get("", response_model=GroupsPublic)
def list_groups(
    db: DatabaseDep, principal: PrincipalDep,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
    cursor: Annotated[str | None, Query(max_length=200)] = None,
) -> dict[str, Any]:
    """Groups, newest first (with status counts, without curves)."""
    groups, next_cursor = store.list_groups(db, principal.user, limit, cursor)
    return {"data": [group_public(g, store.group_jobs(db, g.id)) for g in groups], "next_cursor": next_cursor}


@router.get("/{group_id}", response_model=GroupPublic, responses=errors(404))
def get_group(
    group_id: str, db: DatabaseDep, principal: PrincipalDep,
    metric: Annotated[list[str] | None, Query(max_length=10, description=(
        "Metric names to aggregate (repeat for several); default eval_return_mean."))] = None,
    kind: MetricKind = "eval",
    points: Annotated[int, Query(ge=2, le=1000, description="Grid points of each curve.")] = 100,
    min_seed_fraction: Annotated[float, Query(gt=0, le=1, description=(
        "A grid point needs this fraction of the seeds with data; the curve ends where fewer remain."))] = 0.5,
) -> dict[str, Any]:
    """The group's status counts, its curves over seeds (mean, std, median, IQM and a 95 % bootstrap CI of
    the IQM on a common timestep grid) and its final-performance table."""
    names = metric_names(metric, kind)
    group = store.get_group(db, group_id, principal.user)
    return with_statistics(db, group, store.group_jobs(db, group_id), metrics=names, kind=kind, points=points,
                           min_seed_fraction=min_seed_fraction)


def _action(name: str):
    def act(group_id: str, db: DatabaseDep, settings: SettingsDep, principal: PrincipalDep,
            request: Request) -> dict[str, Any]:
        group, jobs = store.act_on_all(db, group_id, principal.user, name, settings.stale_after_seconds)
        if name == "resume":
            request.app.state.on_job_queued()
        return group_public(group, jobs)

    act.__name__ = f"{name}_group"
    act.__doc__ = {"cancel": "Cancel every unfinished job of the group.",
                   "pause": "Pause every queued or running job of the group (each checkpoints first).",
                   "resume": "Queue every paused job of the group again."}[name]
    return act


for _name in ("cancel", "pause", "resume"):
    router.add_api_route(f"/{{group_id}}/{_name}", _action(_name), methods=["POST"], status_code=202,
                         response_model=GroupPublic, responses=errors(404, 409), name=f"{_name}_group")
