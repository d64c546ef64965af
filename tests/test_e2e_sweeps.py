"""Sweeps through a real ``rltrain serve`` (its sweep scheduler, 2 worker processes): a TPE sweep over
PPO's learning rate with median pruning, and a sweep that carries on after a ``kill -9`` of serve."""

from __future__ import annotations

import time

import pytest

from rltrain import Client
from tests.serving import OPERATOR_KEY, start_server

pytestmark = pytest.mark.timeout(300)

FAST = {"RLTRAIN_SWEEP_INTERVAL": "0.2", "RLTRAIN_METRICS_FLUSH_INTERVAL": "0.1", "RLTRAIN_WARM_UP": "false"}


def test_a_tpe_sweep_with_median_pruning_prunes_and_ranks_its_trials(tmp_path):
    server = start_server(tmp_path, workers=2, **FAST)
    try:
        with Client(server.url, api_key=OPERATOR_KEY) as client:
            job = {"agent": "ppo", "env": "CartPole-v1", "total_timesteps": 16_384,
                   "hyperparameters": {"n_envs": 4, "n_steps": 128},
                   "eval": {"every_timesteps": 2048, "episodes": 3}}
            sweep = client.submit_sweep(
                job=job, space={"learning_rate": {"type": "float", "low": 1e-6, "high": 3e-2, "log": True}},
                n_trials=12, method="tpe", n_seeds=2, max_concurrent=2, sampler_seed=3,
                pruner={"type": "median", "n_startup_trials": 2, "n_warmup_evaluations": 1})
            done = client.wait_sweep(sweep.id, timeout=280, poll_interval=0.5)
            counts = done.trial_counts
            assert done.status == "finished" and sum(counts.values()) == 12 and counts["running"] == 0, counts
            assert counts["pruned"] >= 1 and counts["complete"] >= 2 and counts["failed"] == 0, counts
            complete = [t for t in done.trials if t.state == "complete"]
            assert [t.objective for t in complete] == sorted((t.objective for t in complete), reverse=True)
            assert done.trials[:len(complete)] == complete and done.best == complete[0]
            assert sorted(t.number for t in done.trials) == list(range(12))
            for trial in done.trials:
                group = client.group(trial.group_id, points=2)
                if trial.state == "pruned":
                    jobs = [client.get(job_id) for job_id in group.job_ids]
                    cancelled = [j for j in jobs if j.status == "cancelled"]
                    assert all(j.error is not None and j.error.code == "pruned" for j in cancelled), jobs
                    # Every job has ended (the sweep waits for them), cancelled or done before its cancel landed.
                    assert all(j.status in ("cancelled", "succeeded") for j in jobs), [(j.id, j.status) for j in jobs]
                else:
                    assert group.status["succeeded"] == 2
    finally:
        server.stop()


def test_a_sweep_carries_on_after_kill_9_of_serve(tmp_path):
    env = {**FAST, "RLTRAIN_LEASE_SECONDS": "2"}
    server = start_server(tmp_path, workers=1, **env)
    job = {"agent": "q_learning", "env": "GridWorld-v0", "total_episodes": 400, "eval": {"every_timesteps": 500}}
    with Client(server.url, api_key=OPERATOR_KEY) as client:
        sweep = client.submit_sweep(job=job, space={"learning_rate": {"type": "float", "low": 0.05, "high": 0.5}},
                                    n_trials=6, method="random", n_seeds=1, max_concurrent=1)
        deadline = time.monotonic() + 60
        while len(client.sweep(sweep.id).trials) < 3:
            assert time.monotonic() < deadline, "the sweep did not get to its third trial"
            time.sleep(0.1)
    server.kill_all()
    restarted = start_server(tmp_path, workers=1, **env)
    try:
        with Client(restarted.url, api_key=OPERATOR_KEY) as client:
            done = client.wait_sweep(sweep.id, timeout=150, poll_interval=0.5)
            assert done.status == "finished" and done.trial_counts["complete"] == 6, done.trial_counts
            assert sorted(t.number for t in done.trials) == list(range(6))
            assert len(client.list_groups(limit=50).data) == 6  # one group per trial, none left behind
    finally:
        restarted.stop()
