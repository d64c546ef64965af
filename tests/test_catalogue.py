"""The whole agent catalogue: every allowed (agent, env) pair trains, on-policy agents learn CartPole,
runs are reproducible, GAE is right, and every agent's checkpoint acts like the agent."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rltrain.checkpoint import write_checkpoint
from rltrain.policy import Policy
from rltrain_service.agents.onpolicy import bootstrap_truncated, compute_gae
from rltrain_service.agents.registry import AGENTS
from rltrain_service.agents.trainer import build_agent, run_training
from rltrain_service.envs.catalog import ENVIRONMENTS, env_spaces, make_env
from rltrain_service.jobs.resolve import resolve_hyperparameters
from tests.factories import training_spec
from tests.hooks import RecordingHooks

SMALL = {  # keep the smoke runs tiny
    "dqn": {"learning_starts": 50, "train_freq": 16, "gradient_steps": 2, "hidden_sizes": [16]},
    "ppo": {"n_envs": 2, "n_steps": 16, "n_epochs": 2, "batch_size": 16, "hidden_sizes": [16]},
    "a2c": {"n_envs": 2, "hidden_sizes": [16]},
    "reinforce": {"n_envs": 2, "hidden_sizes": [16], "max_episode_steps": 100},
    "q_learning": {"bins": 4},
}

PAIRS = [(agent, env) for agent, cls in sorted(AGENTS.items()) for env in ENVIRONMENTS
         if cls.unsupported_reason(*env_spaces(env)) is None]


@pytest.fixture(autouse=True)
def one_thread():
    torch.set_num_threads(1)


def hp_for(agent: str, env: str, **extra) -> dict:
    cls = AGENTS[agent]
    given = {k: v for k, v in {**SMALL.get(agent, {}), **extra}.items() if k in cls.Hyperparameters.model_fields}
    return resolve_hyperparameters(cls, env, given, env_spaces(env)[0]).model_dump(mode="json")


def test_the_catalogue_covers_every_agent_and_env():
    assert {"q_learning", "dqn", "reinforce", "a2c", "ppo"} <= set(AGENTS)
    assert set(ENVIRONMENTS) == {"GridWorld-v0", "CartPole-v1", "Acrobot-v1", "MountainCar-v0", "Pendulum-v1",
                                 "FrozenLake-v1", "Taxi-v4", "CliffWalking-v1"}
    assert ("ppo", "Pendulum-v1") in PAIRS and ("dqn", "Pendulum-v1") not in PAIRS
    assert ("q_learning", "Taxi-v4") in PAIRS


@pytest.mark.parametrize("agent, env", PAIRS, ids=[f"{a}-{e}" for a, e in PAIRS])
def test_smoke_every_allowed_pair(agent, env):
    hooks = RecordingHooks()
    config = training_spec(agent, env, hp_for(agent, env), seed=0, total_timesteps=300, eval_every=150,
                           eval_episodes=2, checkpoint_every=200)
    result = run_training(config, hooks)
    assert result.timesteps >= 300
    assert hooks.of_kind("eval") and {c["kind"] for c in hooks.checkpoints} >= {"best", "final", "periodic"}
    final = hooks.checkpoints[-1]
    policy = Policy.from_bytes(write_checkpoint(final["tensors"], final["metadata"]))
    obs, _ = make_env(env).reset(seed=0)
    action = policy.act(obs)
    assert make_env(env).action_space.contains(np.asarray(action, dtype=make_env(env).action_space.dtype)
                                               if isinstance(action, list) else action)


@pytest.mark.parametrize("agent, budget, threshold", [
    ("ppo", 60_000, 475.0),
    ("a2c", 100_000, 475.0),
    ("reinforce", 150_000, 475.0),
])
def test_on_policy_agents_solve_cartpole(agent, budget, threshold):
    hooks = RecordingHooks()
    defaults = hp_for(agent, "CartPole-v1")
    config = training_spec(agent, "CartPole-v1", defaults, seed=1, total_timesteps=budget, eval_every=5000,
                           eval_episodes=10, stop_on_eval_return=threshold)
    result = run_training(config, hooks)
    evals = [round(m[3]["eval_return_mean"]) for m in hooks.of_kind("eval")]
    assert result.best_eval_return >= threshold, evals


def test_same_seed_gives_the_identical_metric_stream():
    def stream(seed):
        hooks = RecordingHooks()
        config = training_spec("ppo", "CartPole-v1", hp_for("ppo", "CartPole-v1"), seed=seed, total_timesteps=3000,
                               eval_every=1000, eval_episodes=3)
        run_training(config, hooks)
        return [(k, t, e, {n: v for n, v in vals.items() if n not in ("steps_per_second", "eval_seconds")})
                for k, t, e, vals in hooks.metrics]

    first, again, other = stream(7), stream(7), stream(8)
    assert first == again
    assert first != other


def test_gae_against_hand_computed_values_with_termination_and_truncation():
    gamma, lam = 0.9, 0.5
    # one env, four steps: step 1 terminates, step 3 is the last of the rollout
    rewards = np.array([[1.0], [2.0], [0.5], [1.0]], dtype=np.float32)
    values = np.array([[0.5], [1.0], [0.2], [0.4]], dtype=np.float32)
    ends = np.array([[False], [True], [False], [False]])
    last = np.array([0.3], dtype=np.float32)
    adv, ret = compute_gae(rewards, values, ends, last, gamma, lam)
    d3 = 1.0 + 0.9 * 0.3 - 0.4
    d2 = 0.5 + 0.9 * 0.4 - 0.2
    d1 = 2.0 - 1.0  # terminal: no bootstrap
    d0 = 1.0 + 0.9 * 1.0 - 0.5
    a3, a2, a1 = d3, d2 + 0.45 * d3, d1
    a0 = d0 + 0.45 * a1
    assert adv[:, 0] == pytest.approx([a0, a1, a2, a3], abs=1e-6)
    assert ret[:, 0] == pytest.approx([a0 + 0.5, a1 + 1.0, a2 + 0.2, a3 + 0.4], abs=1e-6)
    # truncation: the cut-off state's value is folded into the reward; termination gets nothing
    folded = bootstrap_truncated(np.array([1.0, 1.0, 1.0]), np.array([True, False, True]),
                                 np.array([False, False, True]), np.array([5.0, 5.0, 5.0]), 0.9)
    assert folded.tolist() == pytest.approx([1.0 + 4.5, 1.0, 1.0])
    # with lambda = 1 and gamma = 1 GAE returns are plain Monte-Carlo returns
    _, mc = compute_gae(np.ones((3, 1), np.float32), np.zeros((3, 1), np.float32),
                        np.array([[False], [False], [True]]), np.zeros(1, np.float32), 1.0, 1.0)
    assert mc[:, 0].tolist() == [3.0, 2.0, 1.0]


@pytest.mark.parametrize("agent, env", [("ppo", "CartPole-v1"), ("ppo", "Pendulum-v1"), ("a2c", "Acrobot-v1"),
                                        ("reinforce", "CartPole-v1"), ("ppo", "FrozenLake-v1"),
                                        ("q_learning", "Taxi-v4")])
def test_checkpoint_round_trip_per_agent(agent, env):
    hooks = RecordingHooks()
    config = training_spec(agent, env, hp_for(agent, env), seed=2, total_timesteps=500, eval_every=None)
    run_training(config, hooks)
    final = hooks.checkpoints[-1]
    payload = write_checkpoint(final["tensors"], final["metadata"])
    space = make_env(env).observation_space
    space.seed(0)
    observations = [space.sample() for _ in range(100)]
    restored = build_agent(config)
    from rltrain.checkpoint import read_checkpoint

    restored.load_policy_tensors(read_checkpoint(payload).tensors)
    expected = np.asarray(restored.predict(np.asarray(observations)))
    got = np.asarray(Policy.from_bytes(payload).act_batch(observations))
    if np.issubdtype(expected.dtype, np.floating):
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    else:
        assert got.tolist() == expected.tolist()
    assert final["metadata"]["seed"] == 2 and final["metadata"]["versions"]["torch"] == torch.__version__
