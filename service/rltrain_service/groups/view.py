"""How a group looks from outside: its jobs' status counts, and on request its curves and final table.

The curves and the final table are computed from the seeds' stored metrics (their packed series,
``metric_chunks``, superseded points left out, so a resumed seed counts as one run) on every read; the
statistics themselves are not stored.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from rltrain_service.db.engine import Database
from rltrain_service.db.models import Group, Job
from rltrain_service.errors import ValidationFailed
from rltrain_service.groups import aggregate
from rltrain_service.groups.aggregate import Series, Summary
from rltrain_service.groups.store import state, status_counts
from rltrain_service.jobs import metric_chunks

EVAL_RETURN = "eval_return_mean"


def metric_names(asked: list[str] | None, kind: str) -> list[str]:
    """The metrics a read of a group aggregates: those asked for (once each), by default the eval return
    (``return`` for episode metrics); 422 for a name no metric could have."""
    names = list(dict.fromkeys(asked or [EVAL_RETURN if kind == "eval" else "return"]))
    if any(len(name) > 64 for name in names):
        raise ValidationFailed.at(["query", "metric"], "metric names are at most 64 characters")
    return names


def group_public(group: Group, jobs: list[Job]) -> dict[str, Any]:
    """The GroupPublic of a stored group, without curves (those need ``with_statistics``)."""
    return {
        "id": group.id,
        "name": group.name,
        "created_at": group.created_at,
        "seeds": list(group.seeds),
        "job_ids": [job.id for job in jobs],
        "status": status_counts(jobs),
        "state": state(jobs),
        "job": group.spec,
        "pack": group.pack,
        "curves": None,
        "final": None,
    }


def metric_series(db: Database, jobs: list[Job], kind: str, names: list[str]) -> dict[str, dict[str, Series]]:
    """Per metric name, each job's series of that metric (jobs without a value of it are left out), from
    the metrics' packed copy (``jobs/metric_chunks.py``: superseded points are not in it)."""
    series: dict[str, dict[str, Series]] = {name: {} for name in names}
    with db.read() as session:
        for name in names:
            for job in jobs:
                timesteps, values = metric_chunks.read(session, job.id, kind, name)
                if len(values):
                    series[name][job.id] = Series.of(list(zip(timesteps.tolist(), values.tolist(), strict=True)))
    return series


def with_statistics(db: Database, group: Group, jobs: list[Job], *, metrics: list[str], kind: str, points: int,
                    min_seed_fraction: float) -> dict[str, Any]:
    """The GroupPublic with ``curves`` (each of ``metrics`` of ``kind``, on a grid of ``points``) and ``final``."""
    out = group_public(group, jobs)
    series = metric_series(db, jobs, kind, metrics)
    curves = {}
    for name in metrics:
        found = aggregate.curve([series[name][job.id] for job in jobs if job.id in series[name]], points,
                                min_seed_fraction)
        curves[name] = None if found is None else {"kind": kind, **asdict(found)}
    out["curves"] = curves
    evals = series[EVAL_RETURN] if kind == "eval" and EVAL_RETURN in metrics else \
        metric_series(db, jobs, "eval", [EVAL_RETURN])[EVAL_RETURN]
    out["final"] = final_table(jobs, evals)
    return out


def _threshold(job: Job) -> float | None:
    threshold = job.spec.get("stop_on_eval_return")
    return threshold if threshold is not None else job.spec.get("solved_return")


def final_table(jobs: list[Job], evals: dict[str, Series]) -> dict[str, Any]:
    """Per seed its last and best evaluation, whether and when it solved; aggregates over the seeds."""
    rows = []
    for job in jobs:
        found = evals.get(job.id)
        threshold = _threshold(job)
        steps_to_solve = None
        if found is not None and threshold is not None:
            reached = found.values >= threshold
            if reached.any():
                steps_to_solve = int(found.timesteps[reached.argmax()])
        rows.append({
            "job_id": job.id, "seed": job.spec["seed"], "status": job.status, "timesteps": job.progress_timesteps,
            "final_eval_return": None if found is None else float(found.values[-1]),
            "best_eval_return": None if found is None else float(found.values.max()),
            "solved": steps_to_solve is not None, "steps_to_solve": steps_to_solve,
        })
    finals = [r["final_eval_return"] for r in rows if r["final_eval_return"] is not None]
    bests = [r["best_eval_return"] for r in rows if r["best_eval_return"] is not None]
    solved_steps = [r["steps_to_solve"] for r in rows if r["steps_to_solve"] is not None]
    return {
        "seeds": rows,
        "final_eval_return": asdict(Summary.of(finals)) if finals else None,
        "best_eval_return": asdict(Summary.of(bests)) if bests else None,
        "solved_threshold": _threshold(jobs[0]) if jobs else None,
        "fraction_solved": len(solved_steps) / len(rows) if rows else 0.0,
        "steps_to_solve": asdict(Summary.of(solved_steps)) if solved_steps else None,
    }
