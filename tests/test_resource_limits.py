"""Nothing accepted can exhaust the machine: memory (rollouts and buffers with the encoded observation
size), evaluation and checkpoint schedules, and checkpoint sizes are checked at submission; a job that
breaks its worker's memory limit anyway fails with ``memory_limit`` and the worker carries on."""

from __future__ import annotations

import httpx
import pytest

from rltrain_service.jobs.resolve import resolve_job
from rltrain_service.settings import Settings
from rltrain_service.spec import JobCreate
from tests.serving import AUTH, start_server
from tests.test_chaos import job_row, submit, wait_until

API = "/api/v1"


def refused(spec: dict, settings: Settings | None = None) -> str:
    """The 422 message for ``spec`` (fails the test when it is accepted)."""
    from rltrain_service.errors import ValidationFailed

    with pytest.raises(ValidationFailed) as failed:
        resolve_job(JobCreate.model_validate(spec), settings or Settings())
    return failed.value.message


@pytest.mark.parametrize("agent, hyperparameters, field", [
    ("a2c", {"n_envs": 1024, "n_steps": 10_000}, "hyperparameters.n_steps"),
    ("ppo", {"n_envs": 1024, "n_steps": 976}, "hyperparameters.n_steps"),
])
def test_rollouts_of_one_hot_observations_that_would_exhaust_memory_are_refused(agent, hyperparameters, field):
    message = refused({"agent": agent, "env": "Taxi-v4", "total_timesteps": 1_000_000,
                       "hyperparameters": hyperparameters})
    assert message.startswith(field) and "GiB" in message and "rollout" in message


def test_a_replay_buffer_whose_checkpoint_the_database_cannot_store_is_refused():
    message = refused({"agent": "dqn", "env": "Taxi-v4", "total_timesteps": 2_000_000,
                       "hyperparameters": {"buffer_size": 1_000_000}})
    assert message.startswith("hyperparameters.buffer_size")
    small_limit = Settings(max_checkpoint_bytes=10 * 2**20)
    message = refused({"agent": "dqn", "env": "Taxi-v4", "total_timesteps": 100_000,
                       "hyperparameters": {"buffer_size": 20_000}}, small_limit)
    assert message.startswith("hyperparameters.buffer_size") and "checkpoint" in message


def test_an_evaluation_every_step_is_refused():
    message = refused({"agent": "ppo", "env": "CartPole-v1", "total_timesteps": 100_000,
                       "eval": {"every_timesteps": 1, "episodes": 100}}, Settings(max_eval_episodes=100))
    assert message.startswith("eval.every_timesteps")


def test_a_checkpoint_every_step_is_refused():
    message = refused({"agent": "dqn", "env": "CartPole-v1", "total_timesteps": 100_000,
                       "checkpoint": {"every_timesteps": 1, "keep_last": 100}})
    assert message.startswith("checkpoint.every_timesteps")
    message = refused({"agent": "dqn", "env": "CartPole-v1", "total_timesteps": 100_000,
                       "checkpoint": {"every_seconds": 0.2, "keep_last": 3}})
    assert message.startswith("checkpoint.every_seconds")


@pytest.mark.parametrize("spec", [
    {"agent": "dqn", "env": "CartPole-v1", "total_timesteps": 100_000},
    {"agent": "dqn", "env": "Taxi-v4", "total_timesteps": 200_000, "hyperparameters": {"buffer_size": 50_000}},
    {"agent": "ppo", "env": "Taxi-v4", "total_timesteps": 200_000},
    {"agent": "a2c", "env": "FrozenLake-v1", "total_timesteps": 200_000},
    {"agent": "ppo", "env": "CartPole-v1", "total_timesteps": 100_000,
     "eval": {"every_timesteps": 5000, "episodes": 10}, "checkpoint": {"every_timesteps": 1000, "keep_last": 5}},
    {"agent": "q_learning", "env": "GridWorld-v0", "total_episodes": 500,
     "checkpoint": {"every_timesteps": 300, "keep_last": 5}, "eval": {"every_timesteps": 100, "episodes": 2}},
])
def test_ordinary_configurations_are_still_accepted(spec):
    resolve_job(JobCreate.model_validate(spec), Settings())


def test_the_api_names_the_field_in_a_422(api):
    reply = api.post(f"{API}/jobs", json={"agent": "a2c", "env": "Taxi-v4", "total_timesteps": 1_000_000,
                                          "hyperparameters": {"n_envs": 1024, "n_steps": 10_000}})
    assert reply.status_code == 422
    assert reply.json()["error"]["detail"][0]["loc"] == ["hyperparameters", "n_steps"]


@pytest.mark.timeout(180)
def test_a_job_past_its_memory_limit_fails_with_memory_limit_and_the_worker_carries_on(tmp_path):
    server = start_server(tmp_path, workers=1, RLTRAIN_JOB_MEMORY_HEADROOM_BYTES=str(512 * 2**20))
    try:
        from rltrain_service.db.engine import Database

        db = Database(server.database_url)
        hog = submit(server, agent="faulty", env="GridWorld-v0", total_episodes=10, seed=0,
                     hyperparameters={"fail_after_steps": 10, "allocate_bytes": 8 * 2**30})
        failed = wait_until(lambda: (r := job_row(db, hog)).status == "failed" and r, timeout=120)
        assert failed.error_code == "memory_limit", (failed.error_code, failed.error_message)
        assert "memory" in failed.error_message
        after = submit(server, agent="q_learning", env="GridWorld-v0", total_episodes=50, seed=0)
        done = wait_until(lambda: (r := job_row(db, after)).status in ("succeeded", "failed") and r, timeout=120)
        assert done.status == "succeeded"
        assert done.worker_id is None and failed.worker_id is None
        log = (tmp_path / "serve.log").read_text()
        assert "starting a replacement" not in log  # the same worker process ran both
        health = httpx.get(f"{server.url}/healthz", headers=AUTH).json()
        assert health["status"] == "ok"
        db.dispose()
    finally:
        server.stop()


def test_a_packs_memory_counts_the_workers_baseline_once():
    """A pack trains its seeds in one worker process: its estimate is that process's baseline and each
    seed's own share, not the pack size times a whole job's estimate (which refused 8 packed PPO CartPole
    seeds as 3.13 GiB), and it is what the worker's memory limit allows."""
    from rltrain_service.agents.base import WORKER_BASELINE_BYTES, jobs_memory_bytes
    from rltrain_service.errors import ValidationFailed
    from rltrain_service.groups.resolve import resolve_group
    from rltrain_service.jobs.resolve import estimate_job
    from rltrain_service.spec import GroupCreate

    settings = Settings()
    job = {"agent": "ppo", "env": "CartPole-v1", "total_timesteps": 50_000}
    specs = resolve_group(GroupCreate.model_validate({"job": job, "n_seeds": 8, "pack": 8}), settings)
    one = estimate_job(specs[0]).memory_bytes
    assert jobs_memory_bytes([one] * 8) == WORKER_BASELINE_BYTES + 8 * (one - WORKER_BASELINE_BYTES)
    assert 8 * one > settings.max_job_memory_bytes >= jobs_memory_bytes([one] * 8)

    tight = Settings(max_job_memory_bytes=jobs_memory_bytes([one] * 8) - 1)
    with pytest.raises(ValidationFailed) as refused_pack:
        resolve_group(GroupCreate.model_validate({"job": job, "n_seeds": 8, "pack": 8}), tight)
    assert refused_pack.value.detail[0]["loc"] == ["pack"], refused_pack.value.detail
    resolve_group(GroupCreate.model_validate({"job": job, "n_seeds": 8, "pack": 7}), tight)  # one seed less fits
