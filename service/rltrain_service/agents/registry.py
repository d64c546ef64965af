"""The agents jobs may name. Plugins (the ``plugins`` setting) may register more."""

from __future__ import annotations

import difflib

from rltrain_service.agents.a2c import A2C
from rltrain_service.agents.base import Agent
from rltrain_service.agents.dqn import DQN
from rltrain_service.agents.ppo import PPO
from rltrain_service.agents.q_learning import QLearning
from rltrain_service.agents.reinforce import Reinforce

AGENTS: dict[str, type[Agent]] = {cls.name: cls for cls in (QLearning, DQN, Reinforce, A2C, PPO)}


def register_agent(cls: type[Agent]) -> type[Agent]:
    """Make an agent class available to jobs under ``cls.name``; usable as a decorator."""
    AGENTS[cls.name] = cls
    return cls


class UnknownAgent(LookupError):
    """No agent of that name; ``suggestion`` is the closest name, if any."""

    def __init__(self, name: str):
        close = difflib.get_close_matches(name, list(AGENTS), n=1, cutoff=0.6)
        self.suggestion = close[0] if close else None
        hint = f" (did you mean '{self.suggestion}'?)" if self.suggestion else ""
        super().__init__(f"unknown agent '{name}'{hint}; available: {', '.join(sorted(AGENTS))}")


def get_agent_class(name: str) -> type[Agent]:
    try:
        return AGENTS[name]
    except (KeyError, TypeError):
        raise UnknownAgent(str(name)) from None
