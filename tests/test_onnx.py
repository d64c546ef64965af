"""ONNX exports run in onnxruntime: the same greedy actions as the agent's torch network on 1,000
observations, and its outputs within 1e-5; spaces and versions in the model's metadata."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch

from rltrain.checkpoint import read_checkpoint
from rltrain_service.agents.common import encode_observations
from rltrain_service.agents.trainer import build_agent
from rltrain_service.spec import JobSpec

ort = pytest.importorskip("onnxruntime")  # the test extra installs it; CI has it

CASES = {
    "dqn-cartpole": {"agent": "dqn", "env": "CartPole-v1", "total_timesteps": 1500,
                     "hyperparameters": {"learning_starts": 200}},
    "ppo-cartpole": {"agent": "ppo", "env": "CartPole-v1", "total_timesteps": 2048,
                     "hyperparameters": {"n_envs": 4, "n_steps": 128}},
    "a2c-pendulum": {"agent": "a2c", "env": "Pendulum-v1", "total_timesteps": 2000},
    "ppo-taxi": {"agent": "ppo", "env": "Taxi-v4", "total_timesteps": 2048,
                 "hyperparameters": {"n_envs": 4, "n_steps": 128}},
}


def torch_outputs(agent, observation_space, observations: np.ndarray) -> np.ndarray:
    """What the agent's own torch network outputs (Q-values, logits or Gaussian means)."""
    x = torch.from_numpy(encode_observations(observation_space, observations))
    with torch.no_grad():
        net = agent.q_net if hasattr(agent, "q_net") else agent.model.actor
        return net(x).numpy()


@pytest.mark.parametrize("case", list(CASES))
def test_an_onnx_export_acts_like_the_agents_torch_network(api, run_queue, case):
    job = api.post("/api/v1/jobs", json={**CASES[case], "seed": 2, "eval": {"every_timesteps": None}}).json()
    assert job["status"] == "queued", job
    run_queue()
    assert api.get(f"/api/v1/jobs/{job['id']}").json()["status"] == "succeeded"
    response = api.get(f"/api/v1/jobs/{job['id']}/checkpoints/best/onnx")
    assert response.status_code == 200, response.text
    assert response.headers["content-disposition"].endswith('.onnx"')
    session = ort.InferenceSession(response.content, providers=["CPUExecutionProvider"])

    checkpoint = read_checkpoint(api.get(f"/api/v1/jobs/{job['id']}/checkpoints/best/download").content)
    spec = JobSpec.model_validate(api.get(f"/api/v1/jobs/{job['id']}").json()["manifest"]["job"])
    agent = build_agent(spec)
    agent.load_policy_tensors(checkpoint.tensors)
    space = agent.observation_space
    space.seed(0)
    observations = np.stack([np.asarray(space.sample()) for _ in range(1000)])
    fed = observations.astype(np.int64) if observations.dtype.kind in "iu" else observations.astype(np.float32)
    actions, values = session.run(["action", "values"], {"observation": fed})

    expected_values = torch_outputs(agent, space, observations)
    np.testing.assert_allclose(values, expected_values, atol=1e-5, rtol=1e-5)
    expected_actions = agent.predict(observations)
    if actions.dtype == np.int64:
        assert (actions == expected_actions).all()
    else:
        np.testing.assert_allclose(actions, expected_actions, atol=1e-5)
        low, high = np.asarray(agent.action_space.low), np.asarray(agent.action_space.high)
        assert (actions <= high + 1e-6).all() and (actions >= low - 1e-6).all()

    props = {p.key: p.value for p in onnx.load_from_string(response.content).metadata_props}
    assert props["agent"] == CASES[case]["agent"] and props["env"] == CASES[case]["env"]
    assert json.loads(props["observation_space"])["type"] == type(space).__name__
    assert json.loads(props["action_space"])["type"] == type(agent.action_space).__name__
    assert json.loads(props["versions"])["torch"] == torch.__version__
    assert props["checkpoint_id"] == response.headers["x-checkpoint-id"]


def test_a_tabular_policy_has_no_onnx_export_and_says_where_its_export_is(api, run_queue):
    job = api.post("/api/v1/jobs", json={"agent": "q_learning", "env": "GridWorld-v0", "total_episodes": 20}).json()
    run_queue()
    response = api.get(f"/api/v1/jobs/{job['id']}/checkpoints/best/onnx")
    assert response.status_code == 409 and "/policy" in response.json()["error"]["message"]
    assert api.get("/api/v1/jobs/job_nope/checkpoints/best/onnx").status_code == 404
