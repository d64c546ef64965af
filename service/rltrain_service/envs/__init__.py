"""Environments: the seed's GridWorld and the allow-list of Gymnasium ids jobs may use.

Importing this package registers ``GridWorld-v0`` with Gymnasium, so after ``import rltrain_service.envs``
``gym.make("GridWorld-v0")`` works; ``gym.make("rltrain_service.envs:GridWorld-v0")`` imports it by itself.
"""

from rltrain_service.envs.gridworld import GridWorldEnv, register_gridworld

register_gridworld()

__all__ = ["GridWorldEnv", "register_gridworld"]
