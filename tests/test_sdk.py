"""The SDK in-process against the real app: Client over Starlette's TestClient, AsyncClient over
httpx.ASGITransport (with the app's lifespan), typed models and typed errors."""

from __future__ import annotations

import asyncio

import httpx
import pytest

from rltrain import (
    AgentInfo,
    AsyncClient,
    Client,
    Conflict,
    EnvInfo,
    Job,
    JobFields,
    MissingExtra,
    NotFound,
    PolicyTable,
    TransportError,
    Unauthorized,
    ValidationFailed,
)


@pytest.fixture
def sdk(api):
    return Client("http://testserver", http_client=api)


def test_submit_get_list_cancel_with_typed_models(sdk):
    job = sdk.submit(agent="q_learning", env="GridWorld-v0", total_episodes=10, seed=4, name="typed", tags=["a"])
    assert isinstance(job, Job) and job.status == "queued" and job.seed == 4 and job.tags == ["a"]
    assert sdk.get(job.id).id == job.id
    page = sdk.list_jobs(limit=10)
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
    table = sdk.policy_table(job.id)
    assert isinstance(table, PolicyTable) and table.greedy_actions == policy.act_batch(list(range(16)))
    agents, envs = sdk.agents(), sdk.envs()
    assert all(isinstance(a, AgentInfo) for a in agents) and {a.name for a in agents} >= {"q_learning", "dqn"}
    assert all(isinstance(e, EnvInfo) for e in envs) and "GridWorld-v0" in {e.id for e in envs}
    assert next(a for a in agents if a.name == "dqn").defaults["gamma"] == 0.99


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


def test_submit_takes_exactly_the_fields_of_the_servers_job_create(app, sdk):
    """The SDK's one list of submit fields against the OpenAPI document the server publishes."""
    schema = app.openapi()["components"]["schemas"]["JobCreate"]
    assert set(JobFields.__annotations__) == set(schema["properties"])
    job = sdk.submit(agent="q_learning", env="GridWorld-v0", total_episodes=10, time_limit_seconds=60,
                     checkpoint={"every_seconds": 5.0, "keep_last": 2}, stop_on_eval_return=9.0)
    assert (job.time_limit_seconds, job.checkpoint["keep_last"], job.stop_on_eval_return) == (60, 2, 9.0)


def test_both_clients_offer_the_same_documented_methods_and_none_shadows_a_builtin():
    import builtins
    import inspect

    def public(cls):
        return {n: m for n, m in vars(cls).items() if not n.startswith("_") and inspect.isfunction(m)}

    sync, asynchronous = public(Client), public(AsyncClient)
    assert set(sync) - {"close"} == set(asynchronous) - {"aclose"}
    for name, method in [*sync.items(), *asynchronous.items()]:
        assert not hasattr(builtins, name), f"{name} shadows a builtin"
        assert method.__doc__, f"{name} has no docstring"
    for name in set(sync) - {"close"}:
        parameters = inspect.signature(sync[name]).parameters.keys()
        assert parameters == inspect.signature(asynchronous[name]).parameters.keys(), name


def test_load_policy_without_the_policy_extra_names_the_extra(monkeypatch):
    import sys

    from rltrain.policy import Policy

    monkeypatch.setitem(sys.modules, "safetensors", None)  # as if `pip install rltrain` without [policy]
    with pytest.raises(MissingExtra) as info:
        Policy.from_bytes(b"\x00" * 16)
    assert info.value.extra == "policy" and "pip install 'rltrain[policy]'" in str(info.value)


def test_a_401_says_where_the_sdk_looked_for_a_key(app, monkeypatch, tmp_path):
    from fastapi.testclient import TestClient

    monkeypatch.setenv("RLTRAIN_DATA_DIR", str(tmp_path / "empty"))
    with TestClient(app) as http:
        with pytest.raises(Unauthorized) as info:
            Client("http://testserver", http_client=http).get("job_x")
    message = info.value.message
    assert "RLTRAIN_API_KEY" in message and str(tmp_path / "empty" / "api_key") in message, message
    with TestClient(app) as http:
        with pytest.raises(Unauthorized) as info:
            Client("http://testserver", api_key="rlt_wrong", http_client=http).get("job_x")
    assert "the api_key argument" in info.value.message


def test_the_sdk_finds_the_local_servers_key_from_any_directory(app, db, settings, monkeypatch, tmp_path):
    """``serve`` saved its key in the data dir; a client started elsewhere reads it from there."""
    from fastapi.testclient import TestClient

    from rltrain_service.auth import ensure_first_key

    monkeypatch.setenv("RLTRAIN_DATA_DIR", str(settings.data_dir))
    secret = ensure_first_key(db, settings)
    assert secret and settings.key_file.read_text().strip() == secret
    elsewhere = tmp_path / "somewhere" / "else"
    elsewhere.mkdir(parents=True)
    monkeypatch.chdir(elsewhere)
    with TestClient(app) as http:
        assert Client("http://testserver", http_client=http).list_jobs().data == []
