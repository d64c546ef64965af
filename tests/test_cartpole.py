"""FastCartPoleVectorEnv (envs/cartpole.py) steps exactly as Gymnasium's CartPoleVectorEnv, its reference."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv

from rltrain_service.envs.cartpole import FastCartPoleVectorEnv
from rltrain_service.envs.catalog import make_vec_env


def assert_same(got: tuple, want: tuple) -> None:
    for g, w in zip(got[:4], want[:4], strict=True):
        assert g.dtype == w.dtype and g.shape == w.shape
        assert g.tobytes() == w.tobytes(), (g, w)  # bit for bit (a -0.0 for a 0.0 too): no tolerance
    assert got[4] == want[4]


@pytest.mark.parametrize("max_episode_steps,sutton_barto_reward", [(500, False), (37, False), (60, True)])
def test_the_fast_step_is_the_reference_step_bit_for_bit(max_episode_steps, sutton_barto_reward):
    n = 24
    fast = FastCartPoleVectorEnv(n, max_episode_steps=max_episode_steps, sutton_barto_reward=sutton_barto_reward)
    reference = CartPoleVectorEnv(n, max_episode_steps=max_episode_steps, sutton_barto_reward=sutton_barto_reward)
    got, want = fast.reset(seed=3), reference.reset(seed=3)
    assert np.array_equal(got[0], want[0])
    rng = np.random.default_rng(0)
    resets = truncations = terminations = 0
    for t in range(3000):
        # Runs of one action knock the pole over; alternating ones keep it up for a while (long episodes).
        actions = (rng.integers(0, 2, size=n) if t % 400 < 200 else np.full(n, t % 2)).astype(np.int64)
        got, want = fast.step(actions), reference.step(actions)
        assert_same(got, want)
        assert np.array_equal(fast.state, reference.state) and np.array_equal(fast.steps, reference.steps)
        terminations += int(want[2].sum())
        truncations += int(want[3].sum())
        resets += int(fast.prev_done.sum())
    assert terminations > 100 and resets > 100  # the autoreset path ran, and ran often
    if max_episode_steps < 100:
        assert truncations > 10  # and the time limit cut episodes


def test_actions_the_fast_step_does_not_cover_take_the_reference_path():
    fast, reference = FastCartPoleVectorEnv(4), CartPoleVectorEnv(4)
    fast.reset(seed=1)
    reference.reset(seed=1)
    for actions in (np.array([0, 1, 1, 0]), np.array([1, 0, 1, 1], dtype=np.int32),
                    np.array([1, 1, 0, 0], dtype=np.uint8)):
        assert_same(fast.step(actions), reference.step(actions))
    for bad in (np.array([0, 2, 1, 0]), np.array([0, -1, 1, 0]), np.array([0, 1, 1]), np.array([0.0, 1.0, 1.0, 0.0])):
        with pytest.raises(AssertionError):
            reference.step(bad)
        with pytest.raises(AssertionError):
            fast.step(bad)


def test_cartpole_jobs_get_the_fast_env():
    envs = make_vec_env("CartPole-v1", {"max_episode_steps": 50}, 3)
    assert type(envs) is FastCartPoleVectorEnv and envs.num_envs == 3 and envs.max_episode_steps == 50
    envs.close()
