"""Exports: a job's metrics as CSV or JSON lines, a group's curves as CSV, TensorBoard logs of either."""

from __future__ import annotations

import os
from typing import Annotated, Literal

from fastapi import APIRouter, Query
from fastapi.responses import FileResponse, Response, StreamingResponse
from starlette.background import BackgroundTask

from rltrain_service.api.deps import DatabaseDep, PrincipalDep
from rltrain_service.api.openapi import errors
from rltrain_service.api.routes.jobs import SUPERSEDED_HELP
from rltrain_service.exports.tables import curves_csv, metrics_csv, metrics_jsonl
from rltrain_service.exports.tensorboard import tensorboard_archive
from rltrain_service.groups import store as group_store
from rltrain_service.groups.view import metric_names, with_statistics
from rltrain_service.jobs import store

router = APIRouter(tags=["exports"])

MetricKind = Literal["episode", "train", "eval"]


def _attachment(filename: str) -> dict[str, str]:
    return {"Content-Disposition": f'attachment; filename="{filename}"'}


@router.get("/jobs/{job_id}/metrics.csv", response_class=StreamingResponse, responses={
    200: {"content": {"text/csv": {}}, "description": "One row per metric; a column per value name."},
    **errors(404)})
def export_metrics_csv(job_id: str, db: DatabaseDep, principal: PrincipalDep, kind: MetricKind | None = None,
                       include_superseded: Annotated[bool, Query(description=SUPERSEDED_HELP)] = False) -> Response:
    """Every metric of the job (or of one kind), streamed as CSV: ``seq, kind, timestep, episode, time``,
    then one column per value name."""
    store.get_job(db, job_id, principal.user)
    return StreamingResponse(metrics_csv(db, job_id, kind, include_superseded), media_type="text/csv",
                             headers=_attachment(f"{job_id}-metrics.csv"))


@router.get("/jobs/{job_id}/metrics.jsonl", response_class=StreamingResponse, responses={
    200: {"content": {"application/x-ndjson": {}}, "description": "One Metric (as /metrics lists them) per line."},
    **errors(404)})
def export_metrics_jsonl(job_id: str, db: DatabaseDep, principal: PrincipalDep, kind: MetricKind | None = None,
                         include_superseded: Annotated[bool, Query(description=SUPERSEDED_HELP)] = False) -> Response:
    """Every metric of the job (or of one kind), streamed as JSON lines."""
    store.get_job(db, job_id, principal.user)
    return StreamingResponse(metrics_jsonl(db, job_id, kind, include_superseded), media_type="application/x-ndjson",
                             headers=_attachment(f"{job_id}-metrics.jsonl"))


@router.get("/groups/{group_id}/curves.csv", response_class=Response, responses={
    200: {"content": {"text/csv": {}}, "description": "One row per metric and grid point."}, **errors(404)})
def export_group_curves_csv(
    group_id: str, db: DatabaseDep, principal: PrincipalDep,
    metric: Annotated[list[str] | None, Query(max_length=10)] = None, kind: MetricKind = "eval",
    points: Annotated[int, Query(ge=2, le=1000)] = 100,
    min_seed_fraction: Annotated[float, Query(gt=0, le=1)] = 0.5,
) -> Response:
    """The group's aggregate curves (as ``GET /groups/{id}`` computes them) as CSV: ``metric, kind, timestep,
    n_seeds, mean, std, median, iqm, iqm_ci_low, iqm_ci_high``."""
    names = metric_names(metric, kind)
    group = group_store.get_group(db, group_id, principal.user)
    view = with_statistics(db, group, group_store.group_jobs(db, group_id), metrics=names, kind=kind, points=points,
                           min_seed_fraction=min_seed_fraction)
    return Response(curves_csv(view["curves"]), media_type="text/csv", headers=_attachment(f"{group_id}-curves.csv"))


def _archive_response(db: DatabaseDep, runs: dict[str, str], top: str) -> FileResponse:
    path = tensorboard_archive(db, runs, top)
    return FileResponse(path, media_type="application/gzip", filename=f"{top}-tensorboard.tar.gz",
                        background=BackgroundTask(os.unlink, path))


TENSORBOARD_RESPONSES = {200: {"content": {"application/gzip": {}},
                               "description": "A .tar.gz of TensorBoard event files, one run per job."}, **errors(404)}


@router.get("/jobs/{job_id}/tensorboard", response_class=FileResponse, responses=TENSORBOARD_RESPONSES)
def export_job_tensorboard(job_id: str, db: DatabaseDep, principal: PrincipalDep) -> FileResponse:
    """The job's metrics as TensorBoard event files (scalars ``<kind>/<name>`` at each timestep), in a
    ``.tar.gz`` holding ``<job id>/events.out.tfevents...``."""
    store.get_job(db, job_id, principal.user)
    return _archive_response(db, {"": job_id}, job_id)


@router.get("/groups/{group_id}/tensorboard", response_class=FileResponse, responses=TENSORBOARD_RESPONSES)
def export_group_tensorboard(group_id: str, db: DatabaseDep, principal: PrincipalDep) -> FileResponse:
    """Each seed's metrics as its own TensorBoard run (``<group id>/seed_<n>/...``), in one ``.tar.gz``."""
    group_store.get_group(db, group_id, principal.user)
    jobs = group_store.group_jobs(db, group_id)
    return _archive_response(db, {f"seed_{job.spec['seed']}": job.id for job in jobs}, group_id)
