"""A TPE sweep with median pruning through the service, against RL Zoo's own optimiser, side by side:
``python -m bench.sweep [--trials 24] [--seeds 3] [--timesteps 50000] [--skip-zoo]``.

Ours: one ``rltrain serve --workers 2`` on a fresh SQLite file; a sweep of ``--trials`` trials x
``--seeds`` seeds of PPO on CartPole-v1, ``--timesteps`` env steps per run, TPE (5 random trials first),
median pruning (after 5 finished trials, from the second evaluation on), 2 trials at a time, objective
the IQM over seeds of the last evaluation's mean return (10 evaluations of 5 episodes per run). The
space mirrors RL Zoo's PPO space where our PPO has the same hyperparameter (learning rate, n_steps,
batch size, gamma, GAE lambda, clip range, entropy and value coefficients, epochs, gradient clipping,
activation, network width).

The Zoo: ``python -m rl_zoo3.train --algo ppo --env CartPole-v1 -optimize --n-trials N --n-timesteps T
--sampler tpe --pruner median --n-jobs 2`` (one seed per trial), in a subprocess; its best value is the
mean return of its best trial's evaluations (5 episodes). Needs ``pip install rl_zoo3`` (not a project
dependency). Prints both wall times, their ratio, and both best values with what each one is.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time

from bench.common import machine
from bench.service import running_service

SPACE = {
    "learning_rate": {"type": "float", "low": 1e-5, "high": 1.0, "log": True},
    "n_steps": {"type": "choice", "choices": [8, 16, 32, 64, 128, 256]},
    "batch_size": {"type": "choice", "choices": [8, 16, 32, 64, 128, 256]},
    "gamma": {"type": "choice", "choices": [0.9, 0.95, 0.98, 0.99, 0.995, 0.999]},
    "gae_lambda": {"type": "choice", "choices": [0.8, 0.9, 0.92, 0.95, 0.98, 0.99, 1.0]},
    "clip_range": {"type": "choice", "choices": [0.1, 0.2, 0.3, 0.4]},
    "ent_coef": {"type": "float", "low": 1e-8, "high": 0.1, "log": True},
    "vf_coef": {"type": "float", "low": 0.0, "high": 1.0},
    "n_epochs": {"type": "choice", "choices": [1, 5, 10, 20]},
    "max_grad_norm": {"type": "choice", "choices": [0.3, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 2.0, 5.0]},
    "activation": {"type": "choice", "choices": ["tanh", "relu"]},
    "hidden_sizes": {"type": "choice", "choices": [[64], [64, 64], [256, 256]]},
}
EVALUATIONS = 10
EVAL_EPISODES = 5


def ours(trials: int, seeds: int, timesteps: int, pack: int = 1) -> tuple[float, dict]:
    from bench.service import KEY
    from rltrain import Client

    with running_service(workers=2, extra_env={"RLTRAIN_MAX_ACTIVE_JOBS_PER_USER": "1000"}) as service:
        with Client(service.url, api_key=KEY) as client:
            started = time.perf_counter()
            sweep = client.submit_sweep(
                job={"agent": "ppo", "env": "CartPole-v1", "total_timesteps": timesteps,
                     "eval": {"every_timesteps": timesteps // EVALUATIONS, "episodes": EVAL_EPISODES}},
                space=SPACE, n_trials=trials, method="tpe", n_seeds=seeds, max_concurrent=2,
                pruner={"type": "median", "n_startup_trials": 5, "n_warmup_evaluations": 2}, pack=pack)
            done = client.sweep(sweep.id)
            shown = None
            while not done.is_finished:  # polled here, not with wait_sweep, to show progress on stderr
                if done.trial_counts != shown:
                    shown = done.trial_counts
                    print(f"  [{time.perf_counter() - started:7.1f} s] rltrain trials {shown}", file=sys.stderr)
                if time.perf_counter() - started > 6 * 3600:
                    raise TimeoutError(f"sweep {sweep.id} still running after 6 h ({done.trial_counts})")
                time.sleep(1.0)
                done = client.sweep(sweep.id)
            wall = time.perf_counter() - started
    return wall, {"counts": done.trial_counts, "best": done.best.objective if done.best else None,
                  "best_params": done.best.hyperparameters if done.best else None}


def zoo(trials: int, timesteps: int) -> tuple[float, float | None, str]:
    with tempfile.TemporaryDirectory(prefix="rltrain-zoo-") as folder:
        command = [sys.executable, "-m", "rl_zoo3.train", "--algo", "ppo", "--env", "CartPole-v1", "-optimize",
                   "--n-trials", str(trials), "--n-timesteps", str(timesteps), "--sampler", "tpe", "--pruner",
                   "median", "--n-jobs", "2", "--log-folder", folder, "--seed", "0"]
        log = os.path.join(tempfile.gettempdir(), "rltrain-bench-zoo.log")
        print(f"  RL Zoo running; its output goes to {log}", file=sys.stderr)
        started = time.perf_counter()
        with open(log, "w") as sink:
            done = subprocess.run(command, stdout=sink, stderr=subprocess.STDOUT, cwd=folder,
                                  env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=6 * 3600)
        wall = time.perf_counter() - started
        with open(log) as source:
            output = source.read()
    found = re.search(r"Best trial:\s*\n\s*Value:\s*([-0-9.e]+)", output)
    if done.returncode != 0 or found is None:
        return wall, None, output[-2000:]
    return wall, float(found.group(1)), ""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=24)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--timesteps", type=int, default=50_000)
    parser.add_argument("--pack", type=int, default=1, help="Train each trial's seeds packed (1: each alone).")
    parser.add_argument("--skip-zoo", action="store_true")
    args = parser.parse_args()
    our_wall, result = ours(args.trials, args.seeds, args.timesteps, args.pack)
    print(f"machine: {machine()}")
    print(f"rltrain: {args.trials} trials x {args.seeds} seeds ({args.trials * args.seeds} runs) of PPO on "
          f"CartPole-v1, {args.timesteps:,} steps each, TPE + median pruning, 2 workers, pack {args.pack}: "
          f"{our_wall:.1f} s; "
          f"trials {result['counts']}; best IQM over seeds of the last evaluation: {result['best']}")
    print(f"  best hyperparameters: {result['best_params']}")
    if args.skip_zoo:
        return
    zoo_wall, zoo_best, problem = zoo(args.trials, args.timesteps)
    if zoo_best is None:
        print(f"RL Zoo failed after {zoo_wall:.1f} s:\n{problem}")
        return
    print(f"RL Zoo: {args.trials} trials x 1 seed, --n-jobs 2: {zoo_wall:.1f} s; best value (mean return of "
          f"its best trial's evaluations): {zoo_best}")
    print(f"wall time ours / Zoo's: {our_wall / zoo_wall:.3f} (target <= 0.1); best: ours {result['best']} vs "
          f"Zoo {zoo_best}")


if __name__ == "__main__":
    main()
