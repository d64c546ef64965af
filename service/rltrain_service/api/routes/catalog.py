"""The catalogues: which agents and environments jobs may name, with JSON schemas and defaults."""

from __future__ import annotations

from fastapi import APIRouter

from rltrain_service.agents.registry import AGENTS
from rltrain_service.envs.catalog import ENVIRONMENTS, describe_space, env_spaces
from rltrain_service.schemas import AgentInfo, EnvInfo

router = APIRouter(tags=["catalog"])


@router.get("/agents", response_model=list[AgentInfo])
def list_agents() -> list[dict]:
    """Every agent: what it is, the spaces it supports, and its hyperparameters' schema and defaults."""
    return [
        {
            "name": cls.name,
            "description": cls.description,
            "paper": cls.paper,
            "observation_spaces": list(cls.observation_spaces),
            "action_spaces": list(cls.action_spaces),
            "hyperparameters_schema": cls.Hyperparameters.model_json_schema(),
            "defaults": cls.Hyperparameters().model_dump(mode="json"),
            "env_defaults": cls.env_defaults,
        }
        for cls in AGENTS.values()
    ]


@router.get("/envs", response_model=list[EnvInfo])
def list_envs() -> list[dict]:
    """Every allowed environment: its spaces (with default kwargs), kwargs schema and compatible agents."""
    out = []
    for entry in ENVIRONMENTS.values():
        observation_space, action_space = env_spaces(entry.id)
        out.append({
            "id": entry.id,
            "description": entry.description,
            "observation_space": describe_space(observation_space),
            "action_space": describe_space(action_space),
            "env_kwargs_schema": entry.kwargs_model.model_json_schema(),
            "solved_return": entry.solved_return,
            "agents": [name for name, cls in AGENTS.items()
                       if cls.unsupported_reason(observation_space, action_space) is None],
        })
    return out
