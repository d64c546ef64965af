"""A sweep's search space: checked against the agent's hyperparameters before anything runs, the grid a
``grid`` sweep walks, and the Optuna distributions the ``random`` and ``tpe`` samplers draw from.

A choice is sampled by its index (Optuna's categorical distribution holds the indices), so a choice may
be any JSON value, a list of layer sizes included.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
from optuna.distributions import BaseDistribution, CategoricalDistribution, FloatDistribution, IntDistribution

from rltrain_service.agents.packed import unpackable_reason
from rltrain_service.agents.registry import get_agent_class
from rltrain_service.errors import ValidationFailed
from rltrain_service.jobs.resolve import resolve_job
from rltrain_service.settings import Settings
from rltrain_service.spec import Choice, Dimension, FloatRange, IntRange, SweepCreate

#: The metrics a sweep's objective can rank by: what every agent's evaluations report.
OBJECTIVE_METRICS = ("eval_return_mean", "eval_return_std", "eval_length_mean")


def check_sweep(request: SweepCreate, settings: Settings) -> None:
    """422 naming the field for anything wrong with the sweep, before anything is created."""
    if request.name is not None and any(ord(ch) < 32 for ch in request.name):
        raise ValidationFailed.at(["name"], "at most 200 printable characters")
    if request.n_trials > settings.max_sweep_trials:
        raise ValidationFailed.at(["n_trials"], f"at most {settings.max_sweep_trials} trials in a sweep")
    if request.objective.metric not in OBJECTIVE_METRICS:
        raise ValidationFailed.at(["objective", "metric"], f"'{request.objective.metric}' is not an evaluation "
                                                           f"metric; one of {', '.join(OBJECTIVE_METRICS)}")
    if request.job.eval.every_timesteps is None and request.pruner.type != "none":
        raise ValidationFailed.at(["pruner", "type"],
                                  "pruning needs evaluations along the way (job.eval.every_timesteps)")
    base = request.job.model_copy(update={"seed": 0})
    try:
        resolve_job(base, settings)  # names an unknown agent, env or hyperparameter first
    except ValidationFailed as exc:
        raise exc.under("job") from None
    if request.pack > 1 and (reason := unpackable_reason(request.job.agent)) is not None:
        raise ValidationFailed.at(["pack"], reason)
    known = get_agent_class(request.job.agent).Hyperparameters.model_fields
    for name, dimension in request.space.items():
        if name not in known:
            raise ValidationFailed.at(["space", name], f"'{name}' is not a hyperparameter of agent "
                                                       f"'{request.job.agent}' (see GET /agents)")
        if name in request.job.hyperparameters:
            raise ValidationFailed.at(["space", name], "also set in job.hyperparameters; set it in one place")
        try:
            bounds = _bounds(dimension)
        except ValidationFailed as exc:
            raise exc.under("space", name) from None
        for where, value in bounds:
            hyperparameters = {**request.job.hyperparameters, name: value}
            try:
                resolve_job(base.model_copy(update={"hyperparameters": hyperparameters}), settings)
            except ValidationFailed as exc:
                problem = "; ".join(d.get("msg", "") for d in exc.detail or []) or exc.message
                raise ValidationFailed.at(["space", name, *where], f"{value!r} is not a valid {name}: {problem}") \
                    from None
    if request.method == "grid":
        size = math.prod(len(values) for values in grid_values(request).values())
        if size > request.n_trials:
            raise ValidationFailed.at(["n_trials"], f"the grid has {size} points, more than the {request.n_trials} "
                                                    "trials asked for")


def _bounds(dimension: Dimension) -> list[tuple[list[str | int], Any]]:
    """Each value to check against the agent's schema, and where it is in the request."""
    if isinstance(dimension, Choice):
        return [(["choices", i], value) for i, value in enumerate(dimension.choices)]
    if dimension.low >= dimension.high:
        raise ValidationFailed.at(["high"], "the range is empty (high must be above low)")
    if dimension.log and dimension.low <= 0:
        raise ValidationFailed.at(["low"], "a log range must lie above zero")
    return [(["low"], dimension.low), (["high"], dimension.high)]


def grid_values(request: SweepCreate) -> dict[str, list[Any]]:
    """The values a grid sweep takes of each hyperparameter."""
    out: dict[str, list[Any]] = {}
    for name, dimension in request.space.items():
        try:
            out[name] = _grid(dimension)
        except ValueError as exc:
            raise ValidationFailed.at(["space", name, "num"], str(exc)) from None
    return out


def _grid(dimension: Dimension) -> list[Any]:
    if isinstance(dimension, Choice):
        return list(dimension.choices)
    if isinstance(dimension, FloatRange):
        if dimension.num is None:
            raise ValueError("a grid over a float range needs num (how many values)")
        points = (np.geomspace if dimension.log else np.linspace)(dimension.low, dimension.high, dimension.num)
        return [float(v) for v in points]
    if dimension.num is None:
        if dimension.high - dimension.low >= 1000:
            raise ValueError("a grid over more than 1000 integers needs num")
        return list(range(dimension.low, dimension.high + 1))
    points = (np.geomspace if dimension.log else np.linspace)(dimension.low, dimension.high, dimension.num)
    return sorted({int(round(v)) for v in points})


def planned_trials(request: SweepCreate) -> int:
    """How many trials the sweep runs: ``n_trials``, or a smaller grid once."""
    if request.method != "grid":
        return request.n_trials
    return min(request.n_trials, math.prod(len(values) for values in grid_values(request).values()))


def grid_point(request: SweepCreate, number: int) -> dict[str, Any]:
    """The ``number``-th point of the grid (the last hyperparameter varies fastest)."""
    values = grid_values(request)
    return dict(zip(values, next(itertools.islice(itertools.product(*values.values()), number, None)), strict=True))


def distributions(request: SweepCreate) -> dict[str, BaseDistribution]:
    out: dict[str, BaseDistribution] = {}
    for name, dimension in request.space.items():
        if isinstance(dimension, FloatRange):
            out[name] = FloatDistribution(dimension.low, dimension.high, log=dimension.log)
        elif isinstance(dimension, IntRange):
            out[name] = IntDistribution(dimension.low, dimension.high, log=dimension.log)
        else:
            out[name] = CategoricalDistribution(list(range(len(dimension.choices))))
    return out


def to_optuna(request: SweepCreate, params: dict[str, Any]) -> dict[str, Any]:
    """A trial's hyperparameters as Optuna holds them (a choice by its index)."""
    out = {}
    for name, value in params.items():
        dimension = request.space[name]
        out[name] = dimension.choices.index(value) if isinstance(dimension, Choice) else value
    return out


def from_optuna(request: SweepCreate, params: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for name, value in params.items():
        dimension = request.space[name]
        out[name] = dimension.choices[value] if isinstance(dimension, Choice) else value
    return out
