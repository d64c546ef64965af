"""Sweeps in-process: the scheduler's passes driven by the test between jobs run by a real worker. Bad
input, a grid walked in order, the objective computed by hand, ranking, cancel, ownership. The TPE sweep
with pruning and the restart are in tests/test_e2e_sweeps.py, through a real server."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from rltrain_service.sweeps.scheduler import advance_all
from rltrain_service.worker.runner import Worker

from .test_groups import by_hand_iqm

GRIDWORLD = {"agent": "q_learning", "env": "GridWorld-v0", "total_episodes": 60,
             "eval": {"every_timesteps": 300, "episodes": 3}}


@pytest.fixture
def settings(settings):
    settings.run_sweeps = False  # the test drives the passes
    return settings


def run_sweep(api, app, settings, sweep_id: str, limit: int = 200) -> dict:
    """Passes and jobs, one after the other, until the sweep ends."""
    worker = Worker(settings, name="sweep-test-worker")
    try:
        for _ in range(limit):
            advance_all(app.state.db, settings, lambda: None)
            sweep = api.get(f"/api/v1/sweeps/{sweep_id}").json()
            if sweep["status"] != "running":
                return sweep
            worker.run_one()
    finally:
        worker.db.dispose()
    raise AssertionError(f"sweep {sweep_id} did not end")


def sweep_body(**overrides) -> dict:
    body = {"job": GRIDWORLD, "space": {"learning_rate": {"type": "choice", "choices": [0.05, 0.2, 0.5]},
                                        "gamma": {"type": "float", "low": 0.8, "high": 0.99, "num": 2}},
            "method": "grid", "n_trials": 6, "seeds": [0, 1, 2], "max_concurrent": 2}
    return {**body, **overrides}


def test_a_grid_sweep_walks_its_grid_and_ranks_trials_by_the_objective(api, app, settings):
    created = api.post("/api/v1/sweeps", json=sweep_body())
    assert created.status_code == 201, created.text
    sweep = run_sweep(api, app, settings, created.json()["id"])
    assert sweep["status"] == "finished" and sweep["trial_counts"]["complete"] == 6
    grid = [{"learning_rate": lr, "gamma": g} for lr, g in itertools.product([0.05, 0.2, 0.5], [0.8, 0.99])]
    by_number = sorted(sweep["trials"], key=lambda t: t["number"])
    assert [t["hyperparameters"] for t in by_number] == [pytest.approx(point) for point in grid]

    for trial in sweep["trials"]:
        group = api.get(f"/api/v1/groups/{trial['group_id']}").json()
        assert group["seeds"] == [0, 1, 2] and group["status"]["succeeded"] == 3
        lasts = []
        for job_id in group["job_ids"]:
            job = api.get(f"/api/v1/jobs/{job_id}").json()
            assert job["hyperparameters"]["learning_rate"] == trial["hyperparameters"]["learning_rate"]
            evals = api.get(f"/api/v1/jobs/{job_id}/metrics", params={"kind": "eval"}).json()["data"]
            lasts.append(evals[-1]["values"]["eval_return_mean"])
        assert trial["objective"] == pytest.approx(by_hand_iqm(lasts))
    objectives = [t["objective"] for t in sweep["trials"]]
    assert objectives == sorted(objectives, reverse=True)
    assert sweep["best"]["number"] == sweep["trials"][0]["number"]


def test_random_and_tpe_sweeps_sample_inside_the_space_with_the_objective_asked_for(api, app, settings):
    space = {"learning_rate": {"type": "float", "low": 0.01, "high": 0.9, "log": True},
             "gamma": {"type": "choice", "choices": [0.8, 0.9, 0.99]}}
    for method in ("random", "tpe"):
        body = sweep_body(method=method, space=space, n_trials=7, seeds=[0, 1], max_concurrent=3,
                          objective={"metric": "eval_return_mean", "mode": "min", "aggregate": "mean", "at": "best"})
        sweep = run_sweep(api, app, settings, api.post("/api/v1/sweeps", json=body).json()["id"])
        assert sweep["trial_counts"]["complete"] == 7
        for trial in sweep["trials"]:
            assert 0.01 <= trial["hyperparameters"]["learning_rate"] <= 0.9
            assert trial["hyperparameters"]["gamma"] in (0.8, 0.9, 0.99)
            group = api.get(f"/api/v1/groups/{trial['group_id']}").json()
            bests = []
            for job_id in group["job_ids"]:
                evals = api.get(f"/api/v1/jobs/{job_id}/metrics", params={"kind": "eval"}).json()["data"]
                bests.append(min(m["values"]["eval_return_mean"] for m in evals))
            assert trial["objective"] == pytest.approx(float(np.mean(bests)))
        objectives = [t["objective"] for t in sweep["trials"]]
        assert objectives == sorted(objectives)  # mode min: lowest first
        assert len({t["hyperparameters"]["learning_rate"] for t in sweep["trials"]}) == 7


def test_sweep_input_errors_name_the_field_and_create_nothing(api, settings):
    lr = {"type": "float", "low": 0.01, "high": 0.5}
    bad = [
        (sweep_body(space={"nope": lr}), "space.nope"),
        (sweep_body(space={"learning_rate": {**lr, "low": -1.0}}), "space.learning_rate.low"),
        (sweep_body(space={"learning_rate": {**lr, "low": 0.5}}), "space.learning_rate.high"),
        (sweep_body(space={"learning_rate": {**lr, "low": 0.0, "log": True}}), "space.learning_rate.low"),
        (sweep_body(space={"learning_rate": {"type": "choice", "choices": [0.1, -3]}}),
         "space.learning_rate.choices.1"),
        (sweep_body(space={"learning_rate": lr}), "space.learning_rate.num"),  # a grid over a float range
        (sweep_body(n_trials=5), "n_trials"),  # the grid has 6 points
        (sweep_body(method="tpe", n_trials=settings.max_sweep_trials + 1), "n_trials"),
        (sweep_body(objective={"metric": "loss"}), "objective.metric"),
        (sweep_body(job={**GRIDWORLD, "agent": "nope"}), "job.agent"),
        (sweep_body(job={**GRIDWORLD, "hyperparameters": {"gamma": 0.9}}), "space.gamma"),
        (sweep_body(seeds=[1, 1]), "seeds"),
        (sweep_body(pruner={"type": "median"}, job={**GRIDWORLD, "eval": {"every_timesteps": None}}), "pruner.type"),
        (sweep_body(max_concurrent=settings.max_active_jobs_per_user), "max_concurrent"),
        (sweep_body(name="a\nb"), "name"),
    ]
    for body, field in bad:
        response = api.post("/api/v1/sweeps", json=body)
        assert response.status_code == 422, (field, response.text)
        assert response.json()["error"]["message"].startswith(field), (field, response.json())
    assert api.get("/api/v1/sweeps").json()["data"] == [] and api.get("/api/v1/jobs").json()["data"] == []


def test_cancel_stops_a_sweep_and_its_running_trials_and_others_get_404(api, app, db, settings):
    from fastapi.testclient import TestClient

    from rltrain_service.auth import create_key

    sweep_id = api.post("/api/v1/sweeps", json=sweep_body()).json()["id"]
    advance_all(app.state.db, settings, lambda: None)  # starts 2 trials
    sweep = api.get(f"/api/v1/sweeps/{sweep_id}").json()
    assert sweep["trial_counts"]["running"] == 2
    with TestClient(app, headers={"Authorization": f"Bearer {create_key(db, 'bob')[1]}"}) as bob:
        assert bob.get(f"/api/v1/sweeps/{sweep_id}").status_code == 404
        assert bob.post(f"/api/v1/sweeps/{sweep_id}/cancel").status_code == 404
        assert bob.get("/api/v1/sweeps").json()["data"] == []
    cancelled = api.post(f"/api/v1/sweeps/{sweep_id}/cancel")
    assert cancelled.status_code == 202 and cancelled.json()["status"] == "cancelled"
    for trial in cancelled.json()["trials"]:
        assert api.get(f"/api/v1/groups/{trial['group_id']}").json()["status"]["cancelled"] == 3
    advance_all(app.state.db, settings, lambda: None)
    assert len(api.get(f"/api/v1/sweeps/{sweep_id}").json()["trials"]) == 2  # no new trial after the cancel
    assert api.post(f"/api/v1/sweeps/{sweep_id}/cancel").status_code == 409


def test_a_sampled_combination_the_agent_refuses_is_a_failed_trial_that_says_why(api, app, settings):
    taxi = {"agent": "ppo", "env": "Taxi-v4", "total_timesteps": 2048}
    body = {"job": taxi, "space": {"n_envs": {"type": "choice", "choices": [1024]},
                                   "n_steps": {"type": "choice", "choices": [10_000, 32]}},
            "method": "grid", "n_trials": 2, "n_seeds": 1, "max_concurrent": 1}
    created = api.post("/api/v1/sweeps", json=body)
    assert created.status_code == 201, created.text  # each value alone fits; together they do not
    advance_all(app.state.db, settings, lambda: None)
    sweep = api.get(f"/api/v1/sweeps/{created.json()['id']}").json()
    trials = sorted(sweep["trials"], key=lambda t: t["number"])
    assert [t["state"] for t in trials] == ["failed", "running"]
    assert trials[0]["group_id"] is None and "n_envs * n_steps may be at most" in trials[0]["error"]
    assert trials[1]["hyperparameters"] == {"n_envs": 1024, "n_steps": 32} and trials[1]["group_id"]
    api.post(f"/api/v1/sweeps/{created.json()['id']}/cancel").raise_for_status()


def test_a_grid_smaller_than_the_budget_runs_once_and_the_sweep_ends(api, app, settings):
    body = sweep_body(space={"learning_rate": {"type": "choice", "choices": [0.1, 0.3]}}, n_trials=5, seeds=[0],
                      name="x" * 200)  # the longest name: its trials' job names still fit
    sweep = run_sweep(api, app, settings, api.post("/api/v1/sweeps", json=body).json()["id"])
    assert sweep["status"] == "finished" and sweep["trial_counts"]["complete"] == 2
    assert sorted(t["hyperparameters"]["learning_rate"] for t in sweep["trials"]) == [0.1, 0.3]


def test_a_retried_sweep_submission_with_its_idempotency_key_creates_nothing_more(api, app, settings):
    body = sweep_body()
    first = api.post("/api/v1/sweeps", json=body, headers={"Idempotency-Key": "s-1"})
    again = api.post("/api/v1/sweeps", json=body, headers={"Idempotency-Key": "s-1"})
    assert first.status_code == again.status_code == 201 and again.headers["idempotent-replayed"] == "true"
    assert again.json()["id"] == first.json()["id"]
    other = api.post("/api/v1/sweeps", json={**body, "n_trials": 7}, headers={"Idempotency-Key": "s-1"})
    assert other.status_code == 409
    assert len(api.get("/api/v1/sweeps").json()["data"]) == 1


def test_a_sweep_ends_only_after_its_pruned_trials_jobs_have_ended(api, app, settings):
    """The last trial pruned while its job still trains: the cancel is only asked for (the worker stops
    within about a second), so the sweep stays ``running`` until that job is ``cancelled``."""
    from rltrain_service.jobs.checkpoint_store import checkpoint_store
    from rltrain_service.jobs.events import NewEvent
    from rltrain_service.jobs.queue import ProgressUpdate, claim_next_job, finish_job, record_progress
    from rltrain_service.jobs.status import JobStatus

    db = app.state.db
    body = sweep_body(space={"learning_rate": {"type": "choice", "choices": [0.5, 0.05]}}, n_trials=2,
                      seeds=[0], pruner={"type": "median", "n_startup_trials": 1, "n_warmup_evaluations": 0})
    sweep_id = api.post("/api/v1/sweeps", json=body).json()["id"]
    advance_all(db, settings, lambda: None)  # starts both trials
    worker = Worker(settings, name="sweep-test-worker")
    try:
        worker.run_one()  # trial 0's job, to the end
    finally:
        worker.db.dispose()
    advance_all(db, settings, lambda: None)
    trials = {t["number"]: t for t in api.get(f"/api/v1/sweeps/{sweep_id}").json()["trials"]}
    assert trials[0]["state"] == "complete" and trials[1]["state"] == "running", trials
    claim = claim_next_job(db, "a-live-worker", 30)  # trial 1's job, running and heartbeating
    assert claim is not None
    store = checkpoint_store(db)
    worst = NewEvent("metric", {"values": {"eval_return_mean": -1e6}}, kind="eval", timestep=300)
    record_progress(db, store, claim, ProgressUpdate(events=[worst], timesteps=300, episodes=5))
    advance_all(db, settings, lambda: None)
    sweep = api.get(f"/api/v1/sweeps/{sweep_id}").json()
    assert sweep["trial_counts"]["pruned"] == 1, sweep["trial_counts"]
    job = api.get(f"/api/v1/jobs/{claim.job_id}").json()
    assert job["status"] == "running" and job["cancel_requested"], job
    assert sweep["status"] == "running", "the sweep finished while its pruned trial's job still trains"

    finish_job(db, store, claim, JobStatus.CANCELLED, error_code="pruned", error_message="pruned")  # the worker stops
    advance_all(db, settings, lambda: None)
    assert api.get(f"/api/v1/sweeps/{sweep_id}").json()["status"] == "finished"


def test_a_pruned_trial_whose_job_still_trains_counts_against_max_concurrent(api, app, settings):
    """``max_concurrent`` bounds the trials training at once: a pruned trial's job that has yet to stop
    still holds a worker, so the next trial starts only once that job has ended."""
    from rltrain_service.jobs.checkpoint_store import checkpoint_store
    from rltrain_service.jobs.events import NewEvent
    from rltrain_service.jobs.queue import ProgressUpdate, claim_next_job, finish_job, record_progress
    from rltrain_service.jobs.status import JobStatus

    db = app.state.db
    body = sweep_body(space={"learning_rate": {"type": "choice", "choices": [0.5, 0.05, 0.005]}}, n_trials=3,
                      seeds=[0], max_concurrent=1,
                      pruner={"type": "median", "n_startup_trials": 1, "n_warmup_evaluations": 0})
    sweep_id = api.post("/api/v1/sweeps", json=body).json()["id"]

    def trial_states() -> dict[int, str]:
        return {t["number"]: t["state"] for t in api.get(f"/api/v1/sweeps/{sweep_id}").json()["trials"]}

    advance_all(db, settings, lambda: None)  # trial 0
    worker = Worker(settings, name="sweep-test-worker")
    try:
        worker.run_one()  # trial 0's job, to the end
    finally:
        worker.db.dispose()
    advance_all(db, settings, lambda: None)  # trial 0 complete; trial 1 starts
    assert trial_states() == {0: "complete", 1: "running"}
    claim = claim_next_job(db, "a-live-worker", 30)  # trial 1's job, training
    assert claim is not None
    store = checkpoint_store(db)
    worst = NewEvent("metric", {"values": {"eval_return_mean": -1e6}}, kind="eval", timestep=300)
    record_progress(db, store, claim, ProgressUpdate(events=[worst], timesteps=300, episodes=5))
    advance_all(db, settings, lambda: None)  # trial 1 pruned; its job's cancel is asked for
    assert trial_states() == {0: "complete", 1: "pruned"}, "a trial started while a pruned one's job still trains"
    advance_all(db, settings, lambda: None)
    assert 2 not in trial_states()

    finish_job(db, store, claim, JobStatus.CANCELLED, error_code="pruned", error_message="pruned")  # it stops
    advance_all(db, settings, lambda: None)
    assert trial_states() == {0: "complete", 1: "pruned", 2: "running"}
