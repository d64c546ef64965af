"""A run that an evaluation solves stops there: no update after that evaluation, and its ``final``
checkpoint is the policy that evaluation scored, with its numbers (stop_on_eval_return, CONTRACT.md:
"finish early, solved, once an evaluation reaches it")."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rltrain_service.agents.registry import AGENTS
from rltrain_service.agents.trainer import run_packed_training, run_training
from rltrain_service.envs.catalog import env_spaces
from rltrain_service.jobs.resolve import resolve_hyperparameters
from tests.factories import training_spec

from .hooks import RecordingHooks


@pytest.fixture(autouse=True)
def one_thread():
    torch.set_num_threads(1)


def spec(agent: str, env: str, threshold: float, eval_every: int, seed: int = 0):
    hp = resolve_hyperparameters(AGENTS[agent], env, {}, env_spaces(env)[0]).model_dump(mode="json")
    return training_spec(agent, env, hp, seed=seed, total_timesteps=60_000, eval_every=eval_every, eval_episodes=5,
                         stop_on_eval_return=threshold)


def assert_stopped_at_the_solving_evaluation(hooks: RecordingHooks, threshold: float) -> None:
    evals = [(timestep, values["eval_return_mean"]) for _, timestep, _, values in hooks.of_kind("eval")]
    solving = [k for k, (_, mean) in enumerate(evals) if mean >= threshold]
    assert solving, evals
    # The evaluation that reached the threshold is the last one: none runs after it.
    assert solving == [len(evals) - 1], evals
    solved_at, solved_mean = evals[-1]
    final = hooks.checkpoints[-1]
    best = [c for c in hooks.checkpoints if c["kind"] == "best"][-1]
    assert final["kind"] == "final" and best["eval_return"] == solved_mean
    assert final["eval_return"] == solved_mean
    # No update after it: the final checkpoint's weights and optimizer state are the ones it scored.
    # (Its random generators' states move on: the rollout it fell due in was collected to its end.)
    assert final["tensors"].keys() == best["tensors"].keys()
    changed = [name for name, value in final["tensors"].items()
               if not name.startswith("state.rng.") and not np.array_equal(value, best["tensors"][name])]
    assert not changed, f"changed after the solving evaluation at {solved_at}: {changed}"
    # Nor any training statistics of an update after it.
    assert all(timestep <= best["timestep"] for _, timestep, _, _ in hooks.of_kind("train"))


@pytest.mark.parametrize("agent, env, threshold, eval_every", [
    ("ppo", "CartPole-v1", 100.0, 1000),
    ("a2c", "CartPole-v1", 100.0, 1000),
    ("reinforce", "CartPole-v1", 100.0, 1000),
    ("dqn", "CartPole-v1", 100.0, 1024),  # a multiple of train_freq (256): a training round falls due with it
    ("q_learning", "GridWorld-v0", 9.0, 200),
])
def test_a_solved_run_ends_with_the_policy_that_solved_it(agent, env, threshold, eval_every):
    hooks = RecordingHooks()
    result = run_training(spec(agent, env, threshold, eval_every), hooks)
    assert result.solved and result.timesteps < 60_000
    assert_stopped_at_the_solving_evaluation(hooks, threshold)
    assert result.last_eval_return == result.best_eval_return


def test_packed_seeds_that_solve_end_with_the_policy_that_solved_them():
    configs = [spec("ppo", "CartPole-v1", 100.0, 1000, seed=seed) for seed in range(3)]
    hooks = [RecordingHooks() for _ in configs]
    results = {}
    run_packed_training(configs, hooks, [None] * len(configs), lambda i, result: results.__setitem__(i, result))
    assert sorted(results) == [0, 1, 2]
    for i, seed_hooks in enumerate(hooks):
        assert results[i].solved
        assert_stopped_at_the_solving_evaluation(seed_hooks, 100.0)
