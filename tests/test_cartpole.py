"""FastCartPoleVectorEnv (envs/cartpole.py) steps exactly as Gymnasium's CartPoleVectorEnv, its reference."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv

from rltrain_service.envs.cartpole import FastCartPoleVectorEnv, step_together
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


@pytest.mark.parametrize("max_episode_steps,sutton_barto_reward", [(500, False), (37, False), (60, True)])
def test_envs_stepped_together_step_as_each_alone_bit_for_bit(max_episode_steps, sutton_barto_reward):
    """``step_together`` of three envs (their own seeds and sizes) against each stepped alone, through
    terminations, autoresets and time limits: the same arrays, states, step counts and random streams."""
    sizes = (5, 8, 3)

    def make(n: int) -> FastCartPoleVectorEnv:
        return FastCartPoleVectorEnv(n, max_episode_steps=max_episode_steps, sutton_barto_reward=sutton_barto_reward)

    together, alone = [make(n) for n in sizes], [make(n) for n in sizes]
    for k, (a, b) in enumerate(zip(together, alone, strict=True)):
        a.reset(seed=10 + k)
        b.reset(seed=10 + k)
    rng = np.random.default_rng(1)
    resets = truncations = 0
    for t in range(2000):
        actions = (rng.integers(0, 2, size=sum(sizes)) if t % 400 < 200 else np.full(sum(sizes), t % 2))
        got = step_together(together, actions.astype(np.int64))
        assert got is not None
        start = 0
        for a, b in zip(together, alone, strict=True):
            want = b.step(actions[start:start + b.num_envs].astype(np.int64))
            mine = slice(start, start + b.num_envs)
            assert_same((*(x[mine] for x in got), {}), want)
            assert np.array_equal(a.state, b.state) and np.array_equal(a.steps, b.steps)
            assert np.array_equal(a.prev_done, b.prev_done)
            start += b.num_envs
            resets += int(b.prev_done.sum())
            truncations += int(want[3].sum())
    for a, b in zip(together, alone, strict=True):
        assert a.np_random.bit_generator.state == b.np_random.bit_generator.state
    assert resets > 100 and (max_episode_steps > 100 or truncations > 10)


def test_envs_that_do_not_step_alike_are_not_stepped_together():
    """Other settings, another class, actions not 0 or 1: None, and nothing stepped."""
    from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv

    a, b = FastCartPoleVectorEnv(2), FastCartPoleVectorEnv(2, max_episode_steps=50)
    for env in (a, b):
        env.reset(seed=0)
    before = a.state.copy()
    assert step_together([a, b], np.array([0, 1, 1, 0])) is None
    reference = CartPoleVectorEnv(2)
    reference.reset(seed=0)
    assert step_together([a, reference], np.array([0, 1, 1, 0])) is None  # type: ignore[list-item]
    c = FastCartPoleVectorEnv(2)
    c.reset(seed=1)
    assert step_together([a, c], np.array([0, 2, 1, 0])) is None
    assert step_together([a, c], np.array([0, 1, 1])) is None
    assert np.array_equal(a.state, before)
    assert step_together([a, c], np.array([0, 1, 1, 0])) is not None
