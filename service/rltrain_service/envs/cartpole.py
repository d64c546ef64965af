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
dtype) goes to the reference step.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv


class FastCartPoleVectorEnv(CartPoleVectorEnv):
    """``CartPoleVectorEnv`` whose ``step`` makes fewer numpy calls, with the same results."""

    def step(self, action: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        actions = np.asarray(action)
        if (self.state is None or self.kinematics_integrator != "euler" or actions.shape != (self.num_envs,)
                or actions.dtype.kind not in "iu" or (actions >> 1).any()):  # only 0 and 1 shift to 0
            return super().step(action)
        x, x_dot, theta, theta_dot = self.state
        # The reference's sign(action - 0.5) * force_mag, for actions of 0 and 1.
        force = np.where(actions == 1, self.force_mag, -self.force_mag)
        costheta = np.cos(theta)
        sintheta = np.sin(theta)
        temp = (force + self.polemass_length * np.square(theta_dot) * sintheta) / self.total_mass
        thetaacc = (self.gravity * sintheta - costheta * temp) / (
            self.length * (4.0 / 3.0 - self.masspole * np.square(costheta) / self.total_mass)
        )
        xacc = temp - self.polemass_length * thetaacc * costheta / self.total_mass
        x = x + self.tau * x_dot
        x_dot = x_dot + self.tau * xacc
        theta = theta + self.tau * theta_dot
        theta_dot = theta_dot + self.tau * thetaacc
        self.state = np.stack((x, x_dot, theta, theta_dot))
        # |x| > t is x < -t or x > t (negation is exact; NaN passes neither).
        terminated = (np.abs(x) > self.x_threshold) | (np.abs(theta) > self.theta_threshold_radians)
        self.steps += 1
        truncated = self.steps >= self.max_episode_steps
        if self._sutton_barto_reward:
            reward = -np.array(terminated, dtype=np.float32)
        else:
            reward = np.ones(self.num_envs, dtype=np.float32)
        done = self.prev_done  # the sub-envs whose episode ended on the last step start a new one now
        if done.any():
            keep = np.logical_not(done)
            self.state[:, done] = self.np_random.uniform(low=self.low, high=self.high,
                                                         size=(4, int(np.count_nonzero(done))))
            self.steps *= keep
            if self._sutton_barto_reward:
                reward[done] = 0.0
            else:
                reward = keep.astype(np.float32)  # 1, or (+)0 where it resets
            terminated &= keep
            truncated &= keep
        self.prev_done = terminated | truncated
        return self.state.T.astype(np.float32), reward, terminated, truncated, {}
