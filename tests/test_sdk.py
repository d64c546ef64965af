"""The SDK in-process against the real app: Client over Starlette's TestClient, AsyncClient over
httpx.ASGITransport (with the app's lifespan), typed models and typed errors."""

from __future__ import annotations

import asyncio

import httpx
import pytest

from rltrain import AsyncClient, Client, Conflict, Job, NotFound, TransportError, ValidationFailed


@pytest.fixture
def sdk(api):
    return Client("http://testserver", http_client=api)


def test_submit_get_list_cancel_with_typed_models(sdk):
    job = sdk.submit(agent="q_learning", env="GridWorld-v0", total_episodes=10, seed=4, name="typed", tags=["a"])
    assert isinstance(job, Job) and job.status == "queued" and job.seed == 4 and job.tags == ["a"]
    assert sdk.get(job.id).id == job.id
    page = sdk.list(limit=10)
    assert [j.id for j in page.data] == [job.id] and page.next_cursor is None
    assert sdk.cancel(job.id).status == "cancelled"
    with pytest.raises(Conflict) as info:
        sdk.cancel(job.id)
    assert info.value.status_code == 409 and info.value.code == "conflict"


def test_errors_are_typed_and_carry_the_message(sdk):
    with pytest.raises(ValidationFailed) as info:
        sdk.submit(agent="q_learning", env="GridWorld-v0", total_episodes=10, hyperparameters={"gama": 0.9})
    assert "did you mean 'gamma'" in info.value.message
    assert info.value.detail[0]["loc"] == ["hyperparameters", "gama"]
    with pytest.raises(NotFound):
        sdk.get("job_missing")
    with pytest.raises(TypeError):
        sdk.submit(agent="dqn", env="CartPole-v1", total_timesteps=10, learning_rate=0.1)


def test_trained_job_through_the_sdk(sdk, run_queue):
    job = sdk.submit(agent="q_learning", env="GridWorld-v0", total_episodes=600, seed=0)
    run_queue()
    done = sdk.wait(job.id, timeout=5)
    assert done.status == "succeeded" and done.finished_at is not None
    assert len(sdk.metrics(job.id, kind="episode")) == 600
    checkpoints = sdk.checkpoints(job.id)
    assert {c.kind for c in checkpoints} >= {"final"}
    policy = sdk.load_policy(job.id, "latest")
    assert policy.agent == "q_learning" and policy.metadata["seed"] == 0
    assert sdk.predict(job.id, list(range(16))) == policy.act_batch(list(range(16)))
    assert sdk.policy_table(job.id)["greedy_actions"] == policy.act_batch(list(range(16)))
    assert {a["name"] for a in sdk.agents()} >= {"q_learning", "dqn"}
    assert "GridWorld-v0" in {e["id"] for e in sdk.envs()}


def test_async_client_in_process(app, run_queue, api_key):
    async def main():
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with AsyncClient("http://testserver", api_key=api_key, transport=transport) as client:
                job = await client.submit(agent="q_learning", env="GridWorld-v0", total_episodes=100, seed=2)
                await asyncio.to_thread(run_queue)
                done = await client.wait(job.id, timeout=5)
                metrics = await client.metrics(job.id)
                with pytest.raises(NotFound):
                    await client.get("job_missing")
                return done, metrics

    done, metrics = asyncio.run(main())
    assert done.status == "succeeded"
    assert [m.seq for m in metrics] == sorted({m.seq for m in metrics})


def test_unreachable_server_is_a_transport_error():
    with Client("http://127.0.0.1:9", timeout=2, max_retries=0) as client, pytest.raises(TransportError):
        client.health()
