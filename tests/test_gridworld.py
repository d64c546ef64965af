import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from rltrain_service.envs.catalog import make_env
from rltrain_service.envs.gridworld import GridWorldEnv, register_gridworld


def test_passes_gymnasium_env_checker():
    check_env(GridWorldEnv(), skip_render_check=True)
    register_gridworld()
    check_env(gym.make("GridWorld-v0").unwrapped, skip_render_check=True)


def test_optimal_path_reaches_goal_in_six_steps_with_the_seed_rewards():
    env = make_env("GridWorld-v0")
    obs, _ = env.reset(seed=0)
    assert obs == 0
    rewards = []
    for action in (1, 1, 1, 2, 2, 2):  # right x3, down x3
        obs, reward, terminated, truncated, _ = env.step(action)
        rewards.append(reward)
    assert obs == 15 and terminated and not truncated
    assert rewards == [-0.1] * 5 + [10.0]


def test_walls_keep_the_agent_in_place_and_cells_are_row_major():
    env = GridWorldEnv(size=4)
    env.reset()
    assert env.step(0)[0] == 0  # up from (0, 0): wall
    assert env.step(3)[0] == 0  # left: wall
    assert env.step(2)[0] == 4  # down: (1, 0) = 1 * 4 + 0
    assert env.step(1)[0] == 5  # right: (1, 1)


def test_truncates_after_max_steps_without_terminating():
    env = GridWorldEnv(size=5, max_steps=3)
    env.reset()
    results = [env.step(0) for _ in range(3)]
    assert [r[3] for r in results] == [False, False, True]
    assert not any(r[2] for r in results)


@pytest.mark.parametrize("bad", [{"size": 1}, {"max_steps": 0}])
def test_rejects_degenerate_grids(bad):
    with pytest.raises(ValueError):
        GridWorldEnv(**bad)


def test_observation_space_is_discrete_cells():
    env = GridWorldEnv(size=6)
    assert env.observation_space.n == 36
    assert isinstance(env.reset()[0], np.integer)


def test_importing_the_envs_package_registers_gridworld_with_render_fps():
    """A fresh interpreter: importing ``rltrain_service.envs`` is enough for gym.make("GridWorld-v0"), and
    Gymnasium's module-prefixed id imports it by itself."""
    import subprocess
    import sys

    code = ("import gymnasium as gym, rltrain_service.envs; env = gym.make('GridWorld-v0'); "
            "assert env.metadata['render_fps'] > 0, env.metadata; "
            "print(env.unwrapped.__class__.__name__)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and done.stdout.strip() == "GridWorldEnv", done.stderr
    prefixed = "import gymnasium as gym; print(gym.make('rltrain_service.envs:GridWorld-v0').spec.id)"
    done = subprocess.run([sys.executable, "-c", prefixed], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and done.stdout.strip() == "GridWorld-v0", done.stderr


def test_gridworld_renders_ansi_at_its_declared_fps():
    env = gym.make("GridWorld-v0", render_mode="ansi")
    env.reset(seed=0)
    assert env.render() == "A . . .\n. . . .\n. . . .\n. . . G"
    assert GridWorldEnv.metadata["render_fps"] == 4
