"""Resuming from a checkpoint: weights, optimizer, replay buffer, random generators and counters."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from rltrain.checkpoint import read_checkpoint, write_checkpoint
from rltrain_service.agents.base import TrainingContext
from rltrain_service.agents.trainer import build_agent, run_training
from tests.factories import training_spec
from tests.hooks import RecordingHooks
from tests.test_catalogue import hp_for

AGENT_ENVS = [("dqn", "CartPole-v1"), ("ppo", "CartPole-v1"), ("a2c", "CartPole-v1"),
              ("reinforce", "CartPole-v1"), ("q_learning", "GridWorld-v0"), ("ppo", "Pendulum-v1")]


@pytest.fixture(autouse=True)
def one_thread_and_eager_polling(monkeypatch):
    torch.set_num_threads(1)
    # poll the stop flag on every step, so a tiny run cannot finish between two polls
    monkeypatch.setattr(TrainingContext, "_POLL_SECONDS", 0.0)


def config_for(agent, env, budget):
    return training_spec(agent, env, hp_for(agent, env), seed=5, total_timesteps=budget, eval_every=400,
                         eval_episodes=2)


@pytest.mark.parametrize("agent, env", AGENT_ENVS, ids=[f"{a}-{e}" for a, e in AGENT_ENVS])
def test_stop_checkpoint_resume_continues_counters_and_state(agent, env):
    config = config_for(agent, env, 1500)
    first = RecordingHooks(stop_after_timesteps=600)
    stopped = run_training(config, first)
    assert stopped.stopped and 600 <= stopped.timesteps < 1500
    last = first.checkpoints[-1]
    assert last["kind"] == "periodic" and last["timestep"] == stopped.timesteps
    # through bytes, as the worker reads it back from the database
    checkpoint = read_checkpoint(write_checkpoint(last["tensors"], last["metadata"]))

    restored = build_agent(config)
    restored.load_policy_tensors(checkpoint.tensors)
    restored.load_training_state(checkpoint.tensors, checkpoint.metadata["state"])
    again, _ = restored.training_state()
    for name, value in last["tensors"].items():
        if name.startswith("state."):
            np.testing.assert_array_equal(again[name], value, err_msg=name)

    second = RecordingHooks()
    result = run_training(config, second, resume=(checkpoint.tensors, checkpoint.metadata))
    assert result.timesteps >= 1500 and not result.stopped
    steps = [m[1] for m in second.metrics]
    assert steps and min(steps) > stopped.timesteps  # continues, never back to zero
    assert result.episodes >= stopped.episodes
    assert second.checkpoints[-1]["kind"] == "final"
    if agent == "dqn":
        assert checkpoint.metadata["state"]["replay"]["size"] == stopped.timesteps


class SlowEpisodes(RecordingHooks):
    """Each finished episode takes a few milliseconds more, so a short run spans a known minimum of time."""

    def metric(self, kind, timestep, episode, values):
        super().metric(kind, timestep, episode, values)
        if kind == "episode":
            time.sleep(0.005)


@pytest.mark.parametrize("every_seconds, every_timesteps", [(0.1, None), (None, None), (0.1, 1_000_000)])
def test_periodic_checkpoints_fall_due_by_training_time(every_seconds, every_timesteps):
    config = training_spec("q_learning", "GridWorld-v0", hp_for("q_learning", "GridWorld-v0"), seed=0,
                           total_episodes=120, eval_every=None, checkpoint_every_seconds=every_seconds,
                           checkpoint_every=every_timesteps)
    hooks = SlowEpisodes()
    started = time.monotonic()
    run_training(config, hooks)
    elapsed = time.monotonic() - started  # at least 120 x 5 ms
    periodic = [c for c in hooks.checkpoints if c["kind"] == "periodic"]
    if every_seconds is None:
        assert periodic == []
    else:
        # one per 0.1 s of training, give or take the episode in progress when each fell due
        assert elapsed // 0.1 - 1 <= len(periodic) <= elapsed / 0.1 + 1
        steps = [c["timestep"] for c in periodic]
        assert steps == sorted(set(steps))
