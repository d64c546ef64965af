"""Agents learn what the seed promises, handle termination vs truncation, and round-trip checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rltrain.checkpoint import read_checkpoint, write_checkpoint
from rltrain.policy import Policy
from rltrain_service.agents.dqn import DQN, DQNHyperparameters, td_targets
from rltrain_service.agents.q_learning import QLearning, QLearningHyperparameters
from rltrain_service.agents.trainer import build_agent, run_training
from rltrain_service.envs.catalog import make_env
from rltrain_service.envs.gridworld import GridWorldEnv
from rltrain_service.jobs.resolve import resolve_hyperparameters
from tests.factories import training_spec

from .hooks import RecordingHooks


@pytest.fixture(autouse=True)
def one_thread():
    torch.set_num_threads(1)


def resolved(agent_cls, env_id, **given):
    obs_space = make_env(env_id).observation_space
    return resolve_hyperparameters(agent_cls, env_id, given, obs_space).model_dump(mode="json")


def greedy_walk(policy_act, size=4, max_steps=50) -> int | None:
    """Steps the greedy policy takes from start to goal on GridWorld, or None if it never arrives."""
    env = GridWorldEnv(size=size)
    obs, _ = env.reset()
    for step in range(1, max_steps + 1):
        obs, _, terminated, _, _ = env.step(policy_act(obs))
        if terminated:
            return step
    return None


def test_q_learning_gridworld_greedy_policy_is_optimal():
    hooks = RecordingHooks()
    config = training_spec("q_learning", "GridWorld-v0", resolved(QLearning, "GridWorld-v0"),
                           env_kwargs={"size": 4, "max_steps": 100}, seed=0, total_episodes=1000)
    result = run_training(config, hooks)
    assert result.episodes == 1000
    final = hooks.checkpoints[-1]
    assert final["kind"] == "final"
    policy = Policy(final["tensors"], final["metadata"])
    assert greedy_walk(policy.act) == 6
    assert result.best_eval_return == pytest.approx(10.0 - 0.5)  # five steps at -0.1, then +10


def test_q_learning_update_does_not_bootstrap_from_terminal_states_but_does_through_truncation():
    env = make_env("GridWorld-v0")
    agent = QLearning(env.observation_space, env.action_space, QLearningHyperparameters(learning_rate=1.0,
                      gamma=0.5), seed=0)
    agent.q_table[5] = [4.0, 2.0, 0.0, 0.0]
    agent.td_update(0, 1, -0.1, 5, terminated=False)  # a truncated or ordinary step bootstraps
    assert agent.q_table[0, 1] == pytest.approx(-0.1 + 0.5 * 4.0)
    agent.td_update(1, 1, 10.0, 5, terminated=True)
    assert agent.q_table[1, 1] == pytest.approx(10.0)


def test_dqn_td_targets_gate_only_on_termination():
    rewards = torch.tensor([1.0, 1.0])
    next_q = torch.tensor([3.0, 3.0])
    terminated = torch.tensor([1.0, 0.0])
    assert td_targets(rewards, terminated, next_q, 0.9).tolist() == pytest.approx([1.0, 1.0 + 0.9 * 3.0])


def test_dqn_stores_truncated_transitions_as_non_terminal():
    hp = DQNHyperparameters(learning_starts=10_000, hidden_sizes=[8])
    config = training_spec("dqn", "GridWorld-v0", hp.model_dump(), env_kwargs={"size": 2, "max_steps": 2}, seed=3,
                           total_timesteps=400, eval_every=None)
    agent = build_agent(config)
    from rltrain_service.agents.base import TrainingContext

    hooks = RecordingHooks()
    ctx = TrainingContext(config, hooks, lambda: make_env("GridWorld-v0", {"size": 2, "max_steps": 2}),
                          lambda: (0.0, 0.0, 0.0), lambda kind, ret: None)
    agent.learn(ctx)
    buf = agent.buffer
    goal = np.zeros(4, dtype=np.float32)
    goal[3] = 1.0
    reached_goal = np.all(buf.next_observations[: buf.size] == goal, axis=1)
    assert reached_goal.any() and (~reached_goal).any()
    assert np.array_equal(buf.terminated[: buf.size] == 1.0, reached_goal)
    lengths = [int(m[3]["length"]) for m in hooks.of_kind("episode")]
    assert 2 in lengths  # some episodes were cut off by the time limit and stored as non-terminal


def test_dqn_cartpole_defaults_solve_within_100k_steps():
    hooks = RecordingHooks()
    config = training_spec("dqn", "CartPole-v1", resolved(DQN, "CartPole-v1"), seed=0, total_timesteps=100_000,
                           eval_every=5000, eval_episodes=10, stop_on_eval_return=475.0, solved_return=475.0)
    result = run_training(config, hooks)
    evals = [m[3]["eval_return_mean"] for m in hooks.of_kind("eval")]
    assert result.solved and max(evals) >= 475.0, evals
    assert result.timesteps <= 100_000
    assert hooks.of_kind("train"), "training statistics were reported"
    train = hooks.of_kind("train")[-1][3]
    assert {"loss", "q_mean", "steps_per_second"} <= set(train)


@pytest.mark.parametrize("agent_name, env_id, budget", [
    ("q_learning", "GridWorld-v0", {"total_episodes": 50}),
    ("q_learning", "CartPole-v1", {"total_episodes": 20}),
    ("dqn", "CartPole-v1", {"total_timesteps": 1500}),
    ("dqn", "FrozenLake-v1", {"total_timesteps": 1500}),
])
def test_checkpoint_round_trip_gives_the_same_actions(agent_name, env_id, budget):
    cls = {"q_learning": QLearning, "dqn": DQN}[agent_name]
    hp = resolved(cls, env_id, **({"learning_starts": 200} if agent_name == "dqn" else {}))
    hooks = RecordingHooks()
    config = training_spec(agent_name, env_id, hp, seed=1, eval_every=None, **budget)
    agent = build_agent(config)
    from rltrain_service.agents.base import TrainingContext

    ctx = TrainingContext(config, hooks, lambda: make_env(env_id), lambda: (0.0, 0.0, 0.0), lambda k, r: None)
    agent.learn(ctx)
    tensors, spec = agent.policy_tensors()
    payload = write_checkpoint(tensors, {"agent": agent_name, "env": env_id, "policy": spec,
                                         "hyperparameters": hp})
    decoded = read_checkpoint(payload)
    assert decoded.metadata["agent"] == agent_name and decoded.metadata["format"] == "rltrain.checkpoint"

    env = make_env(env_id)
    env.observation_space.seed(0)
    observations = [env.observation_space.sample() for _ in range(300)]
    if env.observation_space.__class__.__name__ == "Box":
        observations = [np.clip(o, -3, 3) for o in observations]
    expected = agent.predict(np.asarray(observations)).tolist()

    sdk_policy = Policy.from_bytes(payload)  # numpy only
    assert sdk_policy.act_batch(observations) == expected

    restored = build_agent(config)  # a fresh agent with other weights, then the checkpoint's
    restored.load_policy_tensors(decoded.tensors)
    assert restored.predict(np.asarray(observations)).tolist() == expected


def test_pickle_never_reaches_the_checkpoint_reader(tmp_path):
    import pickle

    marker = tmp_path / "pwned"

    class Exploit:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    from rltrain.checkpoint import CheckpointFormatError

    with pytest.raises(CheckpointFormatError):
        read_checkpoint(pickle.dumps(Exploit()))
    assert not marker.exists()


def test_q_learning_binned_cartpole_reaches_a_100_episode_mean_of_475():
    hooks = RecordingHooks()
    config = training_spec("q_learning", "CartPole-v1", resolved(QLearning, "CartPole-v1"), seed=0,
                           total_episodes=1500, eval_every=None)
    run_training(config, hooks)
    returns = np.array([m[3]["return"] for m in hooks.of_kind("episode")])
    means = np.convolve(returns, np.ones(100) / 100, mode="valid")
    assert means.max() >= 475.0, means.max()


@pytest.mark.parametrize("max_grad_norm", [0.05, 100.0])  # clipping bites / does not
def test_the_fast_clipped_adam_step_matches_torchs_bit_for_bit(max_grad_norm):
    from rltrain_service.agents.common import adam, clipped_adam_step

    def net():
        torch.manual_seed(0)
        return torch.nn.Sequential(torch.nn.Linear(4, 32), torch.nn.Tanh(), torch.nn.Linear(32, 2))

    ours, reference = net(), net()
    opt_ours, opt_ref = adam(ours.parameters(), lr=2e-3, eps=1e-5), adam(reference.parameters(), lr=2e-3, eps=1e-5)
    params_ours, params_ref = list(ours.parameters()), list(reference.parameters())
    torch_path = []
    step_with_torch = opt_ours.step
    opt_ours.step = lambda: torch_path.append(1) or step_with_torch()
    generator = torch.Generator().manual_seed(1)
    for step in range(20):
        x, y = torch.randn(64, 4, generator=generator), torch.randn(64, 2, generator=generator)
        for model, opt in ((ours, opt_ours), (reference, opt_ref)):
            opt.zero_grad()
            ((model(x) - y) ** 2).mean().backward()
        for opt in (opt_ours, opt_ref):
            for group in opt.param_groups:
                group["lr"] = 2e-3 * (1 - step / 20)  # annealed, as PPO does
        clipped_adam_step(opt_ours, params_ours, max_grad_norm)
        torch.nn.utils.clip_grad_norm_(params_ref, max_grad_norm, foreach=True)
        opt_ref.step()
        for a, b in zip(params_ours, params_ref, strict=True):
            assert torch.equal(a, b), step
    assert len(torch_path) == 1  # only the first step, which creates the optimizer's state
    state_ours, state_ref = opt_ours.state_dict()["state"], opt_ref.state_dict()["state"]
    for key in state_ref:
        for name in ("step", "exp_avg", "exp_avg_sq"):
            assert torch.equal(state_ours[key][name], state_ref[key][name])
