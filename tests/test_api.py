"""The HTTP API against the real app and database (SQLite and PostgreSQL), with a real in-process worker."""

from __future__ import annotations

import hashlib

import pytest

from rltrain.policy import Policy
from rltrain_service.envs.gridworld import GridWorldEnv

from .factories import gridworld_spec

API = "/api/v1"


def submit(api, **overrides):
    response = api.post(f"{API}/jobs", json=gridworld_spec(**overrides))
    assert response.status_code == 201, response.text
    return response


def test_create_returns_201_location_and_resolved_defaults(api):
    response = submit(api)
    job = response.json()
    assert response.headers["location"] == f"{API}/jobs/{job['id']}"
    assert job["status"] == "queued" and job["attempts"] == 0
    assert job["hyperparameters"]["learning_rate"] == 0.1  # defaults filled in
    assert job["env_kwargs"] == {"size": 4, "max_steps": 100}
    assert job["progress"]["fraction"] == 0.0 and job["error"] is None
    assert job["checkpoint"] == {"every_timesteps": None, "every_seconds": 30.0, "keep_last": 3}
    assert api.get(f"{API}/jobs/{job['id']}").json()["id"] == job["id"]


def test_server_picks_and_records_a_seed_when_absent(api):
    spec = gridworld_spec()
    del spec["seed"]
    job = api.post(f"{API}/jobs", json=spec).json()
    assert isinstance(job["seed"], int) and job["seed"] >= 0


def test_unknown_job_is_404_on_every_route(api):
    for method, path in [("get", "/jobs/nope"), ("post", "/jobs/nope/cancel"), ("get", "/jobs/nope/metrics"),
                         ("get", "/jobs/nope/checkpoints"), ("get", "/jobs/nope/checkpoints/best/download"),
                         ("get", "/jobs/nope/policy")]:
        response = getattr(api, method)(f"{API}{path}")
        assert response.status_code == 404, path
        assert response.json()["error"]["code"] == "not_found"
    response = api.post(f"{API}/jobs/nope/predict", json={"observations": [0]})
    assert response.status_code == 404


def test_list_paginates_with_cursor_and_filters(api):
    ids = [submit(api, name=f"j{i}").json()["id"] for i in range(5)]
    api.post(f"{API}/jobs", json={"agent": "dqn", "env": "CartPole-v1", "total_timesteps": 1000})
    page1 = api.get(f"{API}/jobs", params={"limit": 2, "agent": "q_learning"}).json()
    page2 = api.get(f"{API}/jobs", params={"limit": 2, "agent": "q_learning", "cursor": page1["next_cursor"]}).json()
    page3 = api.get(f"{API}/jobs", params={"limit": 2, "agent": "q_learning", "cursor": page2["next_cursor"]}).json()
    seen = [j["id"] for p in (page1, page2, page3) for j in p["data"]]
    assert seen == list(reversed(ids))  # newest first, each once
    assert page3["next_cursor"] is None
    assert [j["agent"] for j in api.get(f"{API}/jobs", params={"env": "CartPole-v1"}).json()["data"]] == ["dqn"]
    assert api.get(f"{API}/jobs", params={"status": "running"}).json()["data"] == []
    assert api.get(f"{API}/jobs", params={"cursor": "garbage!"}).status_code == 422
    import base64

    huge = base64.urlsafe_b64encode(f"v1:{2**70}".encode()).decode().rstrip("=")
    assert api.get(f"{API}/jobs", params={"cursor": huge}).status_code == 422
    assert api.get(f"{API}/jobs", params={"status": "bogus"}).status_code == 422


def test_list_filters_by_tag(api):
    tagged = submit(api, tags=["sweep-a", "baseline"]).json()["id"]
    other = submit(api, tags=["sweep-b"]).json()["id"]
    submit(api)
    assert [j["id"] for j in api.get(f"{API}/jobs", params={"tag": "baseline"}).json()["data"]] == [tagged]
    assert [j["id"] for j in api.get(f"{API}/jobs", params={"tag": "sweep-b"}).json()["data"]] == [other]
    assert api.get(f"{API}/jobs", params={"tag": "sweep"}).json()["data"] == []  # whole tags only
    assert api.get(f"{API}/jobs", params={"tag": "x" * 65}).status_code == 422


def test_cancel_queued_then_finished_is_409(api):
    job_id = submit(api).json()["id"]
    response = api.post(f"{API}/jobs/{job_id}/cancel")
    assert response.status_code == 202 and response.json()["status"] == "cancelled"
    again = api.post(f"{API}/jobs/{job_id}/cancel")
    assert again.status_code == 409 and again.json()["error"]["code"] == "conflict"


def test_trained_job_serves_metrics_checkpoints_policy_and_predict(api, run_queue):
    job_id = submit(api, total_episodes=1000, seed=0, eval={"every_timesteps": 2000, "episodes": 5}).json()["id"]
    assert run_queue() == 1
    job = api.get(f"{API}/jobs/{job_id}").json()
    assert job["status"] == "succeeded", job
    assert job["progress"]["episodes"] == 1000 and job["progress"]["fraction"] == 1.0
    assert job["result"]["best_eval_return"] == pytest.approx(9.5)
    assert job["started_at"] <= job["finished_at"]

    metrics, after = [], 0
    while after is not None:
        page = api.get(f"{API}/jobs/{job_id}/metrics", params={"after": after, "limit": 300}).json()
        metrics += page["data"]
        after = page["next_after"]
    seqs = [m["seq"] for m in metrics]
    assert seqs == sorted(set(seqs))
    episodes = [m for m in metrics if m["kind"] == "episode"]
    assert len(episodes) == 1000 and {"return", "length", "epsilon"} <= set(episodes[0]["values"])
    evals = api.get(f"{API}/jobs/{job_id}/metrics", params={"kind": "eval"}).json()["data"]
    assert evals and all({"eval_return_mean", "eval_return_std"} <= set(m["values"]) for m in evals)

    checkpoints = api.get(f"{API}/jobs/{job_id}/checkpoints").json()["data"]
    kinds = [c["kind"] for c in checkpoints]
    assert kinds.count("best") == 1 and kinds.count("final") == 1
    for ref in ["best", "latest", checkpoints[0]["id"]]:
        response = api.get(f"{API}/jobs/{job_id}/checkpoints/{ref}/download")
        assert response.status_code == 200
        listed = next(c for c in checkpoints if c["id"] == response.headers["x-checkpoint-id"])
        assert hashlib.sha256(response.content).hexdigest() == listed["sha256"]
        assert len(response.content) == listed["size_bytes"]
    latest = api.get(f"{API}/jobs/{job_id}/checkpoints/latest/download").headers["x-checkpoint-id"]
    assert latest == next(c["id"] for c in checkpoints if c["kind"] == "final")

    policy = api.get(f"{API}/jobs/{job_id}/policy").json()
    assert len(policy["q_values"]) == 16 and len(policy["greedy_actions"]) == 16
    assert policy["grid"][3][3] == "goal"
    env = GridWorldEnv()
    obs, _ = env.reset()
    for steps in range(1, 20):  # noqa: B007  (steps is read after the loop)
        obs, _, terminated, _, _ = env.step(policy["greedy_actions"][int(obs)])
        if terminated:
            break
    assert terminated and steps == 6  # the greedy policy from /policy walks the optimal path

    predicted = api.post(f"{API}/jobs/{job_id}/predict", json={"observations": list(range(16))}).json()
    assert predicted["actions"] == policy["greedy_actions"]
    local = Policy.from_bytes(api.get(f"{API}/jobs/{job_id}/checkpoints/best/download").content)
    assert local.act_batch(list(range(16))) == policy["greedy_actions"]

    for bad in ([16], [-1], ["a"], [1.5], [True]):
        response = api.post(f"{API}/jobs/{job_id}/predict", json={"observations": bad})
        assert response.status_code == 422, bad
        assert "observations" in response.json()["error"]["message"]


def test_policy_for_a_non_tabular_agent_is_409(api, run_queue):
    job_id = api.post(f"{API}/jobs", json={"agent": "dqn", "env": "CartPole-v1", "total_timesteps": 300, "seed": 1,
                                           "hyperparameters": {"learning_starts": 100}}).json()["id"]
    run_queue()
    response = api.get(f"{API}/jobs/{job_id}/policy")
    assert response.status_code == 409 and "predict" in response.json()["error"]["message"]
    predicted = api.post(f"{API}/jobs/{job_id}/predict", json={"observations": [[0.0, 0.1, 0.0, -0.1]]})
    assert predicted.status_code == 200 and predicted.json()["actions"][0] in (0, 1)
    wrong_shape = api.post(f"{API}/jobs/{job_id}/predict", json={"observations": [[0.0, 0.1]]})
    assert wrong_shape.status_code == 422 and "shape" in wrong_shape.json()["error"]["message"]


def test_failing_training_ends_failed_with_the_error_and_the_worker_goes_on(api, run_queue, settings):
    import tests.plugins.faulty_agent  # noqa: F401  registers the "faulty" agent

    bad = api.post(f"{API}/jobs", json={"agent": "faulty", "env": "GridWorld-v0", "total_episodes": 10})
    good = submit(api)
    assert run_queue() == 2
    failed = api.get(f"{API}/jobs/{bad.json()['id']}").json()
    assert failed["status"] == "failed"
    assert failed["error"]["code"] == "training_error" and "deliberate failure" in failed["error"]["message"]
    assert api.get(f"{API}/jobs/{good.json()['id']}").json()["status"] == "succeeded"


def test_catalogue_lists_agents_and_envs_with_schemas(api):
    agents = {a["name"]: a for a in api.get(f"{API}/agents").json()}
    assert {"q_learning", "dqn"} <= set(agents)
    dqn = agents["dqn"]
    assert dqn["defaults"]["gamma"] == 0.99
    assert dqn["hyperparameters_schema"]["properties"]["learning_rate"]["description"]
    assert dqn["action_spaces"] == ["Discrete"]
    envs = {e["id"]: e for e in api.get(f"{API}/envs").json()}
    assert envs["GridWorld-v0"]["observation_space"] == {"type": "Discrete", "n": 16, "start": 0}
    assert "dqn" in envs["CartPole-v1"]["agents"] and "dqn" not in envs["Pendulum-v1"]["agents"]
    assert envs["CartPole-v1"]["solved_return"] == 475.0


def test_health_and_openapi(api):
    assert api.get("/healthz").json() == {"status": "ok", "database": "ok", "problem": None, "auth": True}
    assert api.get("/docs").status_code == 200
    schema = api.get("/openapi.json").json()
    assert f"{API}/jobs" in schema["paths"]
