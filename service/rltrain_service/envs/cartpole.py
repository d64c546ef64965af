"""CartPole's vector env with a leaner step: the speed trick beside its reference.

Gymnasium's ``CartPoleVectorEnv.step`` is the reference: the seed's CartPole, all sub-envs at once. Its
arithmetic is a few dozen numpy calls on arrays of ``num_envs`` numbers, so its cost is the calls, not
the numbers (80-130 us a step here whatever the number of envs), and a PPO CartPole job spends 28 % of
its time there (bench/cartpole.py; docs/benchmarks.md). ``FastCartPoleVectorEnv.step`` gives the same
numbers bit for bit with fewer calls: it checks the actions with one integer shift instead of
``action_space.contains``, picks the force with one ``where``, tests the bounds on absolute values,
runs the autoreset only on a step that has one to do, and masks with in-place ``&=`` rather than
boolean indexing (``tests/test_cartpole.py`` steps both side by side, through resets and time limits,
and compares every array's bytes). Anything it does not cover (another integrator, actions of another
dtype) goes to the reference step. ``step_together`` runs the same step for several such envs at once,
as one array of all their sub-envs (a pack of seeds' training envs: agents/packed.py).
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np
from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv


class FastCartPoleVectorEnv(CartPoleVectorEnv):
    """``CartPoleVectorEnv`` whose ``step`` makes fewer numpy calls, with the same results."""

    def step(self, action: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        actions = np.asarray(action)
        if not _fast_step_covers(self, actions, self.num_envs):
            return super().step(action)
        obs, reward, terminated, truncated = _step_all([self], actions)
        return obs, reward, terminated, truncated, {}


#: What makes two CartPole vector envs step alike: their physics, limits and reward.
_SETTINGS = ("gravity", "masscart", "masspole", "length", "force_mag", "tau", "kinematics_integrator",
             "x_threshold", "theta_threshold_radians", "max_episode_steps", "_sutton_barto_reward")


def settings(env: Any) -> tuple[Any, ...]:
    """``env``'s values of what makes CartPole vector envs step alike (None for those it lacks)."""
    return tuple(getattr(env, name, None) for name in _SETTINGS)


def _fast_step_covers(env: CartPoleVectorEnv, actions: np.ndarray, n: int) -> bool:
    """Whether ``_step_all`` covers a step of ``env`` (reset, Euler integration) with ``actions``: ``n``
    integers of 0 or 1."""
    return (env.state is not None and env.kinematics_integrator == "euler" and actions.shape == (n,)
            and actions.dtype.kind in "iu" and not (actions >> 1).any())  # only 0 and 1 shift to 0


def step_together(envs: list[FastCartPoleVectorEnv], actions: np.ndarray,
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """One ``step`` of each env in ``envs``, as one step of their sub-envs side by side (``actions``: the
    first env's actions, then the second's, ...); returns (observations, rewards, terminated, truncated)
    of them all in that order, or None (having stepped nothing) unless they are all reset
    ``FastCartPoleVectorEnv``s of the same settings that ``step`` would step fast with these actions.
    Each env ends as its own ``step`` would leave it, bit for bit: the physics is elementwise, and each
    env's autoresets draw from its own random stream, in its order (``tests/test_cartpole.py``). A pack of
    seeds steps its training envs so (agents/packed.py): one step's numpy calls for all of them."""
    if (not envs or any(type(env) is not FastCartPoleVectorEnv or env.state is None for env in envs)
            or any(settings(env) != settings(envs[0]) for env in envs[1:])
            or not _fast_step_covers(envs[0], actions, sum(env.num_envs for env in envs))):
        return None
    return _step_all(envs, actions)


def _step_all(envs: list[FastCartPoleVectorEnv], actions: np.ndarray,
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The step of ``FastCartPoleVectorEnv`` (one env) and of ``step_together`` (several)."""
    env = envs[0]  # the settings, which every env shares
    one = len(envs) == 1
    # (Gymnasium types ``state`` as None: it is None only before a reset, which both callers refuse.)
    state = cast(np.ndarray, env.state) if one else np.concatenate([cast(np.ndarray, e.state) for e in envs], axis=1)
    x, x_dot, theta, theta_dot = state
    # The reference's sign(action - 0.5) * force_mag, for actions of 0 and 1.
    force = np.where(actions == 1, env.force_mag, -env.force_mag)
    costheta = np.cos(theta)
    sintheta = np.sin(theta)
    temp = (force + env.polemass_length * np.square(theta_dot) * sintheta) / env.total_mass
    thetaacc = (env.gravity * sintheta - costheta * temp) / (
        env.length * (4.0 / 3.0 - env.masspole * np.square(costheta) / env.total_mass)
    )
    xacc = temp - env.polemass_length * thetaacc * costheta / env.total_mass
    x = x + env.tau * x_dot
    x_dot = x_dot + env.tau * xacc
    theta = theta + env.tau * theta_dot
    theta_dot = theta_dot + env.tau * thetaacc
    state = np.stack((x, x_dot, theta, theta_dot))
    # |x| > t is x < -t or x > t (negation is exact; NaN passes neither).
    terminated = (np.abs(x) > env.x_threshold) | (np.abs(theta) > env.theta_threshold_radians)
    steps = env.steps if one else np.concatenate([e.steps for e in envs])
    steps += 1
    truncated = steps >= env.max_episode_steps
    if env._sutton_barto_reward:
        reward = -np.array(terminated, dtype=np.float32)
    else:
        reward = np.ones(len(actions), dtype=np.float32)
    done = env.prev_done if one else np.concatenate([e.prev_done for e in envs])
    # the sub-envs whose episode ended on the last step start a new one now
    if done.any():
        keep = np.logical_not(done)
        start = 0
        for e in envs:  # each from its own random stream
            mine = done[start:start + e.num_envs]
            if mine.any():
                state[:, start:start + e.num_envs][:, mine] = e.np_random.uniform(
                    low=e.low, high=e.high, size=(4, int(np.count_nonzero(mine))))
            start += e.num_envs
        steps *= keep
        if env._sutton_barto_reward:
            reward[done] = 0.0
        else:
            reward = keep.astype(np.float32)  # 1, or (+)0 where it resets
        terminated &= keep
        truncated &= keep
    prev_done = terminated | truncated
    if one:
        env.state, env.steps, env.prev_done = state, steps, prev_done  # type: ignore[assignment]
    else:
        start = 0
        for e in envs:
            end = start + e.num_envs
            e.state = state[:, start:end]  # type: ignore[assignment]
            e.steps, e.prev_done = steps[start:end], prev_done[start:end]
            start = end
    return state.T.astype(np.float32), reward, terminated, truncated
