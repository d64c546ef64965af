"""The allow-list of environments a job may name, each with a validated kwargs model.

Gymnasium's ``make()`` accepts ``module:Env`` ids and imports arbitrary modules, so no user string
ever reaches it: a job names one of the ids below, its ``env_kwargs`` are validated by that id's
model, and only then is the environment built.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass
from typing import Any, Literal

import gymnasium as gym
from gymnasium import spaces
from pydantic import BaseModel, ConfigDict, Field

from rltrain_service.envs.cartpole import FastCartPoleVectorEnv
from rltrain_service.envs.gridworld import register_gridworld


class EnvKwargs(BaseModel):
    """Base of every environment's kwargs: unknown keys, NaN and coercion of types are refused."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


def _episode_limit(default: int) -> Any:
    return Field(default, ge=1, le=100_000, description="Truncate an episode after this many steps.")


class GridWorldKwargs(EnvKwargs):
    size: int = Field(4, ge=2, le=32, description="Side of the square grid.")
    max_steps: int = Field(100, ge=1, le=100_000, description="Truncate an episode after this many steps.")


class CartPoleKwargs(EnvKwargs):
    max_episode_steps: int = _episode_limit(500)
    sutton_barto_reward: bool = Field(False, description="Reward 0 per step and -1 on failure.")


class ClassicControlKwargs(EnvKwargs):
    max_episode_steps: int = _episode_limit(500)


class MountainCarKwargs(EnvKwargs):
    max_episode_steps: int = _episode_limit(200)


class PendulumKwargs(EnvKwargs):
    max_episode_steps: int = _episode_limit(200)
    g: float = Field(10.0, ge=0.0, le=100.0, description="Gravity.")


class FrozenLakeKwargs(EnvKwargs):
    max_episode_steps: int = _episode_limit(100)
    map_name: Literal["4x4", "8x8"] = Field("4x4", description="Which built-in map.")
    is_slippery: bool = Field(True, description="Moves slip sideways with probability 2/3.")


class TaxiKwargs(EnvKwargs):
    max_episode_steps: int = _episode_limit(200)
    is_rainy: bool = Field(False, description="Moves may slip sideways.")
    fickle_passenger: bool = Field(False, description="The passenger may change destination.")


class CliffWalkingKwargs(EnvKwargs):
    # Gymnasium gives CliffWalking no time limit; an untrained agent would wander forever.
    max_episode_steps: int = _episode_limit(500)
    is_slippery: bool = Field(False, description="Moves may slip sideways.")


@dataclass(frozen=True)
class EnvEntry:
    """One allowed environment: its id, what it is, and how its kwargs are validated."""

    id: str
    description: str
    kwargs_model: type[EnvKwargs]
    solved_return: float | None = None

    def make(self, kwargs: dict[str, Any] | None = None, **extra: Any) -> gym.Env:
        """Build the environment from already-validated kwargs."""
        resolved = self.kwargs_model.model_validate(kwargs or {}).model_dump()
        return gym.make(self.id, **resolved, **extra)


ENVIRONMENTS: dict[str, EnvEntry] = {
    e.id: e
    for e in (
        EnvEntry("GridWorld-v0", "The seed's grid: reach the far corner; +10 at the goal, -0.1 per step.",
                 GridWorldKwargs),
        EnvEntry("CartPole-v1", "Balance a pole on a cart; +1 per step, at most 500.", CartPoleKwargs, 475.0),
        EnvEntry("Acrobot-v1", "Swing a two-link arm above a line; -1 per step.", ClassicControlKwargs, -100.0),
        EnvEntry("MountainCar-v0", "Drive an underpowered car up a hill; -1 per step.", MountainCarKwargs, -110.0),
        EnvEntry("Pendulum-v1", "Swing a pendulum up and hold it (continuous torque).", PendulumKwargs),
        EnvEntry("FrozenLake-v1", "Cross a frozen lake without falling into a hole.", FrozenLakeKwargs),
        EnvEntry("Taxi-v4", "Pick up and drop off a passenger on a 5x5 grid.", TaxiKwargs),
        EnvEntry("CliffWalking-v1", "Walk along a cliff edge to the goal; falling costs -100.",
                 CliffWalkingKwargs),
    )
}


class UnknownEnvironment(LookupError):
    """The id is not on the allow-list; ``suggestion`` is the closest allowed id, if any."""

    def __init__(self, env_id: str):
        self.env_id = env_id
        close = difflib.get_close_matches(env_id, list(ENVIRONMENTS), n=1, cutoff=0.6)
        self.suggestion = close[0] if close else None
        hint = f" (did you mean '{self.suggestion}'?)" if self.suggestion else ""
        super().__init__(f"unknown environment '{env_id}'{hint}; allowed: {', '.join(ENVIRONMENTS)}")


def get_env_entry(env_id: str) -> EnvEntry:
    """Look an id up on the allow-list, or raise ``UnknownEnvironment``."""
    register_gridworld()
    try:
        return ENVIRONMENTS[env_id]
    except (KeyError, TypeError):
        raise UnknownEnvironment(str(env_id)) from None


def make_env(env_id: str, kwargs: dict[str, Any] | None = None, **extra: Any) -> gym.Env:
    """Build an allowed environment; the only path from a job's spec to ``gym.make``."""
    return get_env_entry(env_id).make(kwargs, **extra)


def make_vec_env(env_id: str, kwargs: dict[str, Any] | None, n_envs: int) -> gym.vector.VectorEnv:
    """``n_envs`` copies of an allowed env: CartPole's lean vector env (envs/cartpole.py, Gymnasium's
    ``CartPoleVectorEnv`` with a step of fewer numpy calls, tested equal to it); Gymnasium's own
    vectorised implementation where another env has one; else a synchronous vector env in this process."""
    entry = get_env_entry(env_id)
    resolved = entry.kwargs_model.model_validate(kwargs or {}).model_dump()
    if env_id == "CartPole-v1":
        envs = FastCartPoleVectorEnv(num_envs=n_envs, **resolved)
        envs.spec = gym.spec(env_id)
        return envs
    if gym.spec(env_id).vector_entry_point is not None:
        return gym.make_vec(env_id, num_envs=n_envs, vectorization_mode="vector_entry_point", **resolved)
    return gym.vector.SyncVectorEnv([lambda: entry.make(resolved) for _ in range(n_envs)])


def describe_space(space: gym.Space) -> dict[str, Any]:
    """A JSON description of a Gymnasium space, for the catalogue and for checkpoints."""
    if isinstance(space, spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    if isinstance(space, spaces.Box):
        return {
            "type": "Box",
            "shape": list(space.shape),
            "dtype": str(space.dtype),
            "low": [float(x) for x in space.low.flatten()],
            "high": [float(x) for x in space.high.flatten()],
        }
    return {"type": type(space).__name__}


_SPACES_CACHE: dict[tuple[str, str], tuple[gym.Space, gym.Space]] = {}


def env_spaces(env_id: str, kwargs: dict[str, Any] | None = None) -> tuple[gym.Space, gym.Space]:
    """The (observation, action) spaces of an environment built with these kwargs (cached)."""
    entry = get_env_entry(env_id)
    resolved = entry.kwargs_model.model_validate(kwargs or {})
    key = (env_id, resolved.model_dump_json())
    if key not in _SPACES_CACHE:
        env = entry.make(resolved.model_dump())
        _SPACES_CACHE[key] = (env.observation_space, env.action_space)
        env.close()
    return _SPACES_CACHE[key]


