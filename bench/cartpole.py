"""CartPole's lean vector env (envs/cartpole.py) against Gymnasium's CartPoleVectorEnv, side by side.

Each side steps the same seeded env with the same actions, in alternating rounds in this process:
random actions (an untrained policy: episodes of about 20 steps, an autoreset on nearly every vector
step) and a balancing rule (push towards where the pole leans: a trained policy's long episodes, up to
the 500-step limit). The figure is microseconds per vector step (the rule's two numpy calls included,
on both sides alike), the median over rounds.

    python -m bench.cartpole [--steps 20000] [--rounds 5]   # --steps: the random actions' steps
    python -m bench.cartpole --training [--rounds 3]   # PPO CartPole-v1 jobs to solved, solo and packed

``--training`` trains PPO seeds 0-3 on CartPole-v1 to solved (the packed bench's evaluation: 20
episodes every 2,500 steps, stop at 475, at most 100k steps) one after another and then packed, once
with each env (the reference swapped in where jobs and packed evaluations build theirs), alternating.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv

from bench.common import machine
from rltrain_service.envs.cartpole import FastCartPoleVectorEnv


def per_step_us(env_type: type[CartPoleVectorEnv], num_envs: int, actions: np.ndarray | None) -> float:
    """Microseconds per step with these actions, or (None) with the balancing rule for ``steps`` steps."""
    env = env_type(num_envs)
    obs, _ = env.reset(seed=0)
    steps = len(actions) if actions is not None else BALANCING_STEPS
    started = time.perf_counter()
    if actions is not None:
        for row in actions:
            env.step(row)
    else:
        for _ in range(steps):
            obs = env.step((obs[:, 2] + obs[:, 3] > 0).astype(np.int64))[0]
    elapsed = time.perf_counter() - started
    env.close()
    return elapsed / steps * 1e6


BALANCING_STEPS = 20_000


def training_seconds(reference: bool) -> tuple[float, float]:
    """Seconds to train seeds 0-3 one after another, then packed, with Gymnasium's env or the fast one."""
    import rltrain_service.agents.packed as packed
    import rltrain_service.envs.catalog as catalog
    from bench.agents import _spec
    from rltrain_service.agents.base import NullHooks
    from rltrain_service.agents.trainer import run_packed_training, run_training

    env_type = CartPoleVectorEnv if reference else FastCartPoleVectorEnv
    catalog.FastCartPoleVectorEnv = packed.FastCartPoleVectorEnv = env_type  # type: ignore[misc]
    try:
        specs = [_spec("ppo", "CartPole-v1", seed, 2500, 20, total_timesteps=100_000, stop_on_eval_return=475.0)
                 for seed in range(4)]
        started = time.perf_counter()
        for spec in specs:
            run_training(spec, NullHooks())
        solo = time.perf_counter() - started
        started = time.perf_counter()
        run_packed_training(specs, [NullHooks() for _ in specs], [None] * len(specs), lambda i, result: None)
        return solo, time.perf_counter() - started
    finally:
        catalog.FastCartPoleVectorEnv = packed.FastCartPoleVectorEnv = FastCartPoleVectorEnv  # type: ignore[misc]


def training(rounds: int) -> None:
    import torch

    torch.set_num_threads(1)
    times: dict[bool, list[tuple[float, float]]] = {True: [], False: []}
    for round_ in range(rounds):
        for reference in (True, False) if round_ % 2 == 0 else (False, True):
            times[reference].append(training_seconds(reference))
    for label, kind in (("one after another", 0), ("packed", 1)):
        ref = statistics.median(t[kind] for t in times[True])
        fast = statistics.median(t[kind] for t in times[False])
        print(f"PPO CartPole-v1 seeds 0-3 to solved, {label}, median of {rounds}: Gymnasium's env {ref:.2f} s, "
              f"fast env {fast:.2f} s, ratio {fast / ref:.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--training", action="store_true", help="PPO jobs to solved with each env instead.")
    args = parser.parse_args()
    print(f"machine: {machine()}")
    if args.training:
        training(args.rounds)
        return
    for policy in ("random", "balancing"):
        for num_envs in (1, 8, 20, 80):
            actions = (np.random.default_rng(num_envs).integers(0, 2, size=(args.steps, num_envs))
                       if policy == "random" else None)
            times: dict[str, list[float]] = {"gymnasium": [], "fast": []}
            for round_ in range(args.rounds):
                order = [("gymnasium", CartPoleVectorEnv), ("fast", FastCartPoleVectorEnv)]
                for name, env_type in order if round_ % 2 == 0 else order[::-1]:
                    times[name].append(per_step_us(env_type, num_envs, actions))
            reference, fast = statistics.median(times["gymnasium"]), statistics.median(times["fast"])
            print(f"{policy} actions, {num_envs:>2} envs, {args.rounds} rounds: Gymnasium {reference:.1f} us/step, "
                  f"fast {fast:.1f} us/step, ratio {fast / reference:.2f}")


if __name__ == "__main__":
    main()
