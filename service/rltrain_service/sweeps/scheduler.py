"""One pass over a running sweep: finish, prune or follow its running trials, then start new ones.

Everything a pass needs is in the database (the sweep's request, its trials, their groups' jobs and
metrics), so a pass can run after any restart and carries the sweep on where it was. Optuna is the
sampler and the pruner: each pass builds an in-memory study from the stored trials (finished ones with
their objective, pruned and failed ones, running ones with their parameters) and asks it. The service's
tables stay the one record of the sweep.

A trial is a group of seeds. Its objective: per seed the objective metric at its last (or best)
evaluation, aggregated over the seeds (IQM by default). Its intermediate value at evaluation ``k`` (what
the median pruner compares): the same aggregate of each seed's ``k``-th evaluation (best so far, for
``at: best``), once every seed has made it.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import numpy as np
import optuna
from optuna.trial import TrialState, create_trial
from sqlalchemy import distinct, func, select, update
from sqlalchemy.orm import Session

from rltrain_service.db.engine import Database
from rltrain_service.db.models import Group, Job, Sweep, SweepTrial, utcnow
from rltrain_service.errors import Conflict, RateLimited, ValidationFailed
from rltrain_service.groups import aggregate
from rltrain_service.groups import store as group_store
from rltrain_service.groups.aggregate import Series
from rltrain_service.groups.resolve import resolve_group
from rltrain_service.groups.view import metric_series
from rltrain_service.jobs import store as job_store
from rltrain_service.jobs.status import TERMINAL, JobStatus
from rltrain_service.settings import Settings
from rltrain_service.spec import GroupCreate, SweepCreate
from rltrain_service.sweeps import space
from rltrain_service.sweeps.store import FINISHED, RUNNING, get_sweep, sweep_trials

log = logging.getLogger("rltrain.sweeps")
optuna.logging.set_verbosity(optuna.logging.WARNING)

#: Random trials TPE draws before it models the results (RL Zoo uses 5 too).
TPE_STARTUP_TRIALS = 5
STATES = {"complete": TrialState.COMPLETE, "pruned": TrialState.PRUNED, "failed": TrialState.FAIL,
          "running": TrialState.RUNNING}


def aggregate_over_seeds(values: list[float], how: str) -> float:
    x = np.asarray(values, dtype=float)
    if how == "iqm":
        return float(aggregate.iqm(x))
    return float(np.median(x) if how == "median" else x.mean())


def _per_seed(series: Series, at: str, mode: str) -> np.ndarray:
    """Each evaluation's value, or the best so far (``at: best``)."""
    if at == "last":
        return series.values
    return np.maximum.accumulate(series.values) if mode == "max" else np.minimum.accumulate(series.values)


def trial_values(request: SweepCreate, jobs: list[Job],
                 by_job: dict[str, Series]) -> tuple[float | None, dict[str, float]]:
    """(objective over every seed's last or best evaluation, or None if a seed has none; intermediate
    aggregates by evaluation index, as far as every seed has got)."""
    objective = request.objective
    runs = [_per_seed(by_job[job.id], objective.at, objective.mode) for job in jobs if job.id in by_job]
    if len(runs) < len(jobs):
        return None, {}
    depth = min(len(run) for run in runs)
    intermediate = {str(k): aggregate_over_seeds([run[k] for run in runs], objective.aggregate) for k in range(depth)}
    final = aggregate_over_seeds([run[-1] for run in runs], objective.aggregate)
    return final, intermediate


def _study(request: SweepCreate, trials: list[SweepTrial], sampler: optuna.samplers.BaseSampler | None = None,
           pruner: optuna.pruners.BasePruner | None = None) -> optuna.Study:
    study = optuna.create_study(direction="maximize" if request.objective.mode == "max" else "minimize",
                                sampler=sampler, pruner=pruner)
    distributions = space.distributions(request)
    for trial in trials:
        state = STATES[trial.state]
        study.add_trial(create_trial(
            params=space.to_optuna(request, trial.params), distributions=distributions, state=state,
            value=trial.objective if state == TrialState.COMPLETE else None,
            intermediate_values={int(k): v for k, v in trial.intermediate.items()}))
    return study


def next_params(request: SweepCreate, trials: list[SweepTrial]) -> dict[str, Any]:
    """The hyperparameters of trial number ``len(trials)``."""
    number = len(trials)
    if request.method == "grid":
        return space.grid_point(request, number)
    seed = (request.sampler_seed + number) % 2**32
    sampler: optuna.samplers.BaseSampler = (
        optuna.samplers.RandomSampler(seed=seed) if request.method == "random"
        else optuna.samplers.TPESampler(seed=seed, n_startup_trials=TPE_STARTUP_TRIALS))
    study = _study(request, trials, sampler=sampler)
    return space.from_optuna(request, study.ask(space.distributions(request)).params)


def should_prune(request: SweepCreate, others: list[SweepTrial], trial: SweepTrial,
                 intermediate: dict[str, float]) -> bool:
    """Optuna's MedianPruner on this trial's intermediate values, against the other trials."""
    config = request.pruner
    if config.type != "median" or not intermediate:
        return False
    pruner = optuna.pruners.MedianPruner(n_startup_trials=config.n_startup_trials,
                                         n_warmup_steps=config.n_warmup_evaluations)
    study = _study(request, [t for t in others if t.state != "running"], pruner=pruner)
    study.enqueue_trial(space.to_optuna(request, trial.params))
    asked = study.ask(space.distributions(request))
    for step, value in sorted((int(k), v) for k, v in intermediate.items()):
        asked.report(value, step)
    return asked.should_prune()


def _finish_trial(db: Database, trial: SweepTrial, state: str, objective: float | None,
                  intermediate: dict[str, float]) -> None:
    with db.write() as session:
        session.execute(update(SweepTrial).where(SweepTrial.pk == trial.pk).values(
            state=state, objective=objective, intermediate=intermediate,
            finished_at=utcnow() if state != "running" else None))
    trial.state, trial.objective, trial.intermediate = state, objective, intermediate


def follow_trial(db: Database, settings: Settings, request: SweepCreate, trials: list[SweepTrial],
                 trial: SweepTrial) -> None:
    """Finish a running trial whose jobs have all ended, or prune it, or record how far it has got."""
    assert trial.group_id is not None  # a running trial has its group
    jobs = group_store.group_jobs(db, trial.group_id)
    metric = request.objective.metric
    objective, intermediate = trial_values(request, jobs, metric_series(db, jobs, "eval", [metric])[metric])
    if all(job.status in TERMINAL for job in jobs):
        ok = all(job.status == JobStatus.SUCCEEDED for job in jobs) and objective is not None
        _finish_trial(db, trial, "complete" if ok else "failed", objective if ok else None, intermediate)
        return
    if intermediate != trial.intermediate:
        if should_prune(request, trials, trial, intermediate):
            log.info("sweep %s: trial %d pruned at evaluation %s", trial.sweep_id, trial.number, max(intermediate))
            for job in jobs:
                if job.status not in TERMINAL:
                    try:
                        job_store.request_cancel(db, job.id, None, settings.stale_after_seconds, reason="pruned")
                    except Conflict:
                        pass  # it finished meanwhile
            _finish_trial(db, trial, "pruned", None, intermediate)
            return
        _finish_trial(db, trial, "running", None, intermediate)


def start_trial(db: Database, settings: Settings, sweep: Sweep, request: SweepCreate, number: int,
                params: dict[str, Any]) -> SweepTrial:
    """The trial's group of seeds and the trial's row, in one transaction."""
    job = request.job.model_copy(update={"hyperparameters": {**request.job.hyperparameters, **params},
                                         "name": f"{(sweep.name or sweep.id)[:180]} trial {number}"})
    group_request = GroupCreate(job=job, seeds=request.seeds, n_seeds=request.n_seeds, pack=request.pack)
    specs = resolve_group(group_request, settings)
    trial = SweepTrial(sweep_id=sweep.id, number=number, params=params, state="running", objective=None,
                       intermediate={}, created_at=utcnow())

    def add_trial(session: Session, group: Group) -> None:
        trial.group_id = group.id
        session.add(trial)

    group_store.create_group(db, group_request, specs, owner=sweep.owner,
                             max_active=settings.max_active_jobs_per_user, also=add_trial)
    return trial


def refused_trial(db: Database, sweep: Sweep, number: int, params: dict[str, Any], problem: str) -> SweepTrial:
    """A trial whose hyperparameters the agent refused: failed at once, without a group (the samplers
    learn from it like any failed trial)."""
    trial = SweepTrial(sweep_id=sweep.id, number=number, params=params, group_id=None, state="failed",
                       objective=None, intermediate={}, error=problem[:2000], created_at=utcnow(),
                       finished_at=utcnow())
    with db.write() as session:
        session.add(trial)
    log.info("sweep %s: trial %d refused: %s", sweep.id, number, problem)
    return trial


def _pruned_trials_still_stopping(db: Database, trials: list[SweepTrial]) -> int:
    """How many pruned trials have a job that has yet to end: its cancel was asked for, and a running job's
    worker stops within about a second (or, if that worker died, once its lease ends). Such a trial still
    holds a worker, so it counts against ``max_concurrent``, and the sweep is ``finished`` only once every
    job it started has ended."""
    groups = [t.group_id for t in trials if t.state == "pruned" and t.group_id is not None]
    if not groups:
        return 0
    with db.read() as session:
        return session.scalar(select(func.count(distinct(Job.group_id)))
                              .where(Job.group_id.in_(groups), Job.status.not_in(TERMINAL))) or 0


def advance(db: Database, settings: Settings, sweep_id: str, on_job_queued: Callable[[], None]) -> None:
    """One pass over the sweep (``sweep_id`` must be running)."""
    sweep = get_sweep(db, sweep_id)
    if sweep.status != RUNNING:
        return
    request = SweepCreate.model_validate(sweep.request)
    trials = sweep_trials(db, sweep_id)
    for trial in trials:
        if trial.state == "running":
            follow_trial(db, settings, request, trials, trial)
    running = sum(t.state == "running" for t in trials)
    stopping = _pruned_trials_still_stopping(db, trials)
    planned = space.planned_trials(request)
    while running + stopping < request.max_concurrent and len(trials) < planned:
        params = next_params(request, trials)
        try:
            trials.append(start_trial(db, settings, sweep, request, len(trials), params))
        except RateLimited as exc:  # the owner's active-job limit: try again on a later pass
            log.info("sweep %s waits to start trial %d: %s", sweep_id, len(trials), exc.message)
            break
        except ValidationFailed as exc:  # a combination the agent refuses (a batch larger than a rollout)
            trials.append(refused_trial(db, sweep, len(trials), params, exc.message))
            continue
        running += 1
        on_job_queued()
    if len(trials) >= planned and running == 0 and stopping == 0:
        with db.write() as session:
            session.execute(update(Sweep).where(Sweep.id == sweep_id, Sweep.status == RUNNING)
                            .values(status=FINISHED, finished_at=utcnow()))
        log.info("sweep %s finished: %d trials", sweep_id, len(trials))


def advance_all(db: Database, settings: Settings, on_job_queued: Callable[[], None]) -> None:
    """A pass over every running sweep; one that fails is logged and tried again on the next pass."""
    with db.read() as session:
        ids = list(session.scalars(select(Sweep.id).where(Sweep.status == RUNNING).order_by(Sweep.pk)))
    for sweep_id in ids:
        try:
            advance(db, settings, sweep_id, on_job_queued)
        except Exception:
            log.exception("sweep %s: the pass failed; trying again on the next one", sweep_id)
