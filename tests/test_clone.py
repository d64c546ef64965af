"""Clone and reproduce: a clone with overrides, every job's manifest (API and checkpoints), and the same
manifest submitted again giving the same metric stream."""

from __future__ import annotations

import pytest

from rltrain.checkpoint import read_metadata

from .factories import gridworld_spec

PPO_CARTPOLE = {"agent": "ppo", "env": "CartPole-v1", "total_timesteps": 3072, "seed": 11,
                "hyperparameters": {"n_envs": 4, "n_steps": 128},
                "eval": {"every_timesteps": 1024, "episodes": 3}}


def stream(api, job_id: str) -> list[tuple]:
    """The job's metrics without what measures wall time (their times, ``eval_seconds``, steps per second):
    what must repeat."""
    metrics = api.get(f"/api/v1/jobs/{job_id}/metrics", params={"limit": 5000}).json()["data"]
    return [(m["kind"], m["timestep"], m["episode"], {k: v for k, v in m["values"].items() if "second" not in k})
            for m in metrics]


def test_a_clone_merges_its_overrides_over_the_original_and_keeps_the_seed(api):
    original = api.post("/api/v1/jobs", json=gridworld_spec(seed=42, hyperparameters={"gamma": 0.9},
                                                            eval={"every_timesteps": 200, "episodes": 4})).json()
    response = api.post(f"/api/v1/jobs/{original['id']}/clone",
                        json={"hyperparameters": {"learning_rate": 0.3}, "total_episodes": 80, "eval": {"episodes": 2}})
    assert response.status_code == 201, response.text
    clone = response.json()
    assert response.headers["location"] == f"/api/v1/jobs/{clone['id']}" and clone["id"] != original["id"]
    assert clone["seed"] == 42 and clone["total_episodes"] == 80
    assert clone["hyperparameters"] == {**original["hyperparameters"], "learning_rate": 0.3}
    assert clone["hyperparameters"]["gamma"] == 0.9
    assert clone["eval"] == {"every_timesteps": 200, "episodes": 2}
    reseeded = api.post(f"/api/v1/jobs/{original['id']}/clone", json={"seed": 7}).json()
    assert reseeded["seed"] == 7 and reseeded["hyperparameters"] == original["hyperparameters"]
    assert api.post(f"/api/v1/jobs/{original['id']}/clone", json={}).json()["seed"] == 42


def test_clone_input_errors_name_the_field(api, app, db):
    from fastapi.testclient import TestClient

    from rltrain_service.auth import create_key

    job_id = api.post("/api/v1/jobs", json=gridworld_spec()).json()["id"]
    for body, field in [({"agent": "dqn"}, "agent"), ({"hyperparameters": {"nope": 1}}, "hyperparameters.nope"),
                        ({"total_episodes": 0}, "total_episodes"), ({"seed": -1}, "seed")]:
        response = api.post(f"/api/v1/jobs/{job_id}/clone", json=body)
        assert response.status_code == 422, response.text
        assert field in response.json()["error"]["message"], (field, response.json())
    assert api.post("/api/v1/jobs/job_nope/clone", json={}).status_code == 404
    with TestClient(app, headers={"Authorization": f"Bearer {create_key(db, 'bob')[1]}"}) as bob:
        assert bob.post(f"/api/v1/jobs/{job_id}/clone", json={}).status_code == 404
    assert len(api.get("/api/v1/jobs").json()["data"]) == 1


def test_every_job_has_a_manifest_in_its_api_response_and_its_checkpoints(api, run_queue):
    import gymnasium
    import torch

    job = api.post("/api/v1/jobs", json=gridworld_spec(seed=3)).json()
    manifest = job["manifest"]
    assert manifest["seed"] == 3 and manifest["versions"] is None and manifest["device"] is None  # not claimed yet
    assert manifest["job"]["seed"] == 3 and "solved_return" not in manifest["job"]
    run_queue()
    manifest = api.get(f"/api/v1/jobs/{job['id']}").json()["manifest"]
    assert manifest["device"] == "cpu"
    versions = manifest["versions"]
    assert versions["torch"] == torch.__version__ and versions["gymnasium"] == gymnasium.__version__
    assert manifest["service_version"] == manifest["versions"]["rltrain"]
    checkpoints = api.get(f"/api/v1/jobs/{job['id']}/checkpoints").json()["data"]
    assert checkpoints
    for checkpoint in checkpoints:
        payload = api.get(f"/api/v1/jobs/{job['id']}/checkpoints/{checkpoint['id']}/download").content
        assert read_metadata(payload)["manifest"] == manifest


@pytest.mark.parametrize("spec", [gridworld_spec(seed=5, total_episodes=150), PPO_CARTPOLE],
                         ids=["q_learning-gridworld", "ppo-cartpole"])
def test_the_same_manifest_submitted_again_gives_the_same_metric_stream(api, run_queue, spec):
    first = api.post("/api/v1/jobs", json=spec).json()
    run_queue()
    manifest = api.get(f"/api/v1/jobs/{first['id']}").json()["manifest"]
    again = api.post("/api/v1/jobs", json=manifest["job"])
    assert again.status_code == 201, again.text
    run_queue()
    assert api.get(f"/api/v1/jobs/{again.json()['id']}").json()["status"] == "succeeded"
    expected = stream(api, first["id"])
    assert len(expected) > 10 and stream(api, again.json()["id"]) == expected
    clone = api.post(f"/api/v1/jobs/{first['id']}/clone", json={}).json()
    run_queue()
    assert stream(api, clone["id"]) == expected
