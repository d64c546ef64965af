"""Exploration schedules and discounted returns, as the seed document defines them.

The three epsilon schedules are the seed's ``linear_decay``, ``exponential_decay`` and ``step_decay``;
``discounted_returns`` is its ``compute_returns``: G_t = r_t + gamma * G_{t+1}.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

ScheduleKind = Literal["linear", "exponential", "step"]


def linear_decay(step: float, duration: float, start: float = 1.0, end: float = 0.01) -> float:
    """Fall in a straight line from ``start`` to ``end`` over ``duration`` steps, then stay at ``end``."""
    return max(end, start - (start - end) * step / duration)


def exponential_decay(step: int, start: float = 1.0, decay_rate: float = 0.995, end: float = 0.01) -> float:
    """Multiply by ``decay_rate`` every step, never below ``end``."""
    return max(end, start * decay_rate**step)


def step_decay(step: int, start: float = 1.0, drop_rate: float = 0.5, drop_every: int = 200,
               end: float = 0.01) -> float:
    """Multiply by ``drop_rate`` once every ``drop_every`` steps, never below ``end``."""
    return max(end, start * drop_rate ** (step // drop_every))


@dataclass(frozen=True)
class EpsilonSchedule:
    """Epsilon for epsilon-greedy exploration.

    ``exponential`` and ``step`` advance once per finished episode, as in the seed. ``linear`` follows
    the fraction of the job's budget used so far and reaches ``end`` once ``fraction`` of it is spent.
    """

    kind: ScheduleKind
    start: float
    end: float
    fraction: float = 1.0
    decay_rate: float = 0.995
    drop_rate: float = 0.5
    drop_every: int = 200

    def value(self, episode: int, budget_used: float) -> float:
        if self.kind == "linear":
            return linear_decay(budget_used, self.fraction, self.start, self.end)
        if self.kind == "exponential":
            return exponential_decay(episode, self.start, self.decay_rate, self.end)
        return step_decay(episode, self.start, self.drop_rate, self.drop_every, self.end)


def discounted_returns(rewards: Sequence[float], gamma: float) -> list[float]:
    """G_t for every step of one finished episode: G_t = r_t + gamma * G_{t+1}, G_T = 0."""
    returns = [0.0] * len(rewards)
    g = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        g = rewards[t] + gamma * g
        returns[t] = g
    return returns
