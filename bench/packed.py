"""Packed seeds against separate jobs, through one running service, side by side.

A group of 8 PPO seeds on CartPole-v1 (the bench's evaluation: 20 episodes every 2,500 env steps; each
seed stops once an evaluation averages 475, or at 100k steps), submitted to ``rltrain serve`` with 2
workers: once as 8 separate jobs (``pack`` 1), once packed (``pack`` 4: two packs of four, one per
worker). The clock runs from the submit until every seed's job has ended; the runs alternate, so both
sides see the same machine.

    python -m bench.packed [--repeats 3] [--seeds 8] [--first-seed 0] [--pack 4] [--workers 2] [--timeline]
    python -m bench.packed --in-process [--repeats 3]   # training alone, no service, no evaluation: S solo runs
                                                        # vs S packed, alternated
"""

from __future__ import annotations

import argparse
import statistics
import time

from bench.common import machine
from bench.service import KEY, running_service

EVAL_EVERY = 2500
EVAL_EPISODES = 20


def group_wall(client, seeds: int, pack: int, timeline: bool = False, first_seed: int = 0,
               ) -> tuple[float, dict[str, int], list[float | None]]:
    """Seconds from submit until every job of the group ended; the status counts; each seed's best eval.
    With ``timeline``, prints each seed's job: when it started and ended (seconds from the submit, by the
    API's clock) and its env steps, by start then end: a pack's seeds start together."""
    submitted, started = time.time(), time.perf_counter()
    group = client.submit_group(
        agent="ppo", env="CartPole-v1", total_timesteps=100_000, stop_on_eval_return=475.0,
        eval={"every_timesteps": EVAL_EVERY, "episodes": EVAL_EPISODES},
        seeds=list(range(first_seed, first_seed + seeds)), pack=pack)
    done = client.wait_group(group.id, timeout=1800, poll_interval=0.1)
    wall = time.perf_counter() - started
    best = [seed.best_eval_return for seed in done.final.seeds] if done.final else []
    if timeline and done.final:
        rows = []
        for seed in done.final.seeds:
            job = client.get(seed.job_id)
            start = job.started_at.timestamp() - submitted if job.started_at else float("nan")
            end = job.finished_at.timestamp() - submitted if job.finished_at else float("nan")
            rows.append((start, end, seed.seed, seed.timesteps))
        for start, end, seed_number, steps in sorted(rows):
            print(f"  seed {seed_number}: started +{start:.2f} s, ended +{end:.2f} s, {steps:,} steps "
                  f"({steps / max(end - start, 1e-9):,.0f} a second)")
    return wall, done.status, best


def in_process(sizes: tuple[int, ...] = (2, 4, 8), steps: int = 10_000, repeats: int = 3) -> None:
    """S seeds trained one after another against the same S packed, in this process, without evaluations
    and with one budget (every seed stays in the pack to the end): what the batched model itself saves, the
    best a pack of S can do. The two sides alternate (solo first on even repeats, packed first on odd
    ones), so a drift of the machine's speed falls on both."""
    from bench.agents import _spec, torch_single_thread
    from rltrain_service.agents.base import NullHooks
    from rltrain_service.agents.trainer import run_training

    torch_single_thread()  # as a worker trains (``settings.torch_threads``), and as ``machine()`` says
    run_training(_spec("ppo", "CartPole-v1", 0, None, 1, total_timesteps=2000), NullHooks())  # warm-up
    for size in sizes:
        specs = [_spec("ppo", "CartPole-v1", seed, None, 1, total_timesteps=steps) for seed in range(size)]
        pairs = []
        for repeat in range(repeats):
            if repeat % 2 == 0:
                alone = _one_after_another(specs)
                pairs.append((alone, _packed(specs)))
            else:
                together = _packed(specs)
                pairs.append((_one_after_another(specs), together))
        ratios = [together / alone for alone, together in pairs]
        print(f"{size} seeds x {steps:,} steps, no evaluation: one after another "
              f"{', '.join(f'{a:.2f}' for a, _ in pairs)} s; packed {', '.join(f'{p:.2f}' for _, p in pairs)} s; "
              f"ratio {', '.join(f'{r:.2f}' for r in ratios)} (median {statistics.median(ratios):.2f})")


def _one_after_another(specs: list) -> float:
    """Seconds to train each spec alone, one after another."""
    from rltrain_service.agents.base import NullHooks
    from rltrain_service.agents.trainer import run_training

    started = time.perf_counter()
    for spec in specs:
        run_training(spec, NullHooks())
    return time.perf_counter() - started


def _packed(specs: list) -> float:
    """Seconds to train the specs as one pack."""
    from rltrain_service.agents.base import NullHooks
    from rltrain_service.agents.trainer import run_packed_training

    started = time.perf_counter()
    run_packed_training(specs, [NullHooks() for _ in specs], [None] * len(specs), lambda i, result: None)
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--pack", type=int, default=4)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--first-seed", type=int, default=0,
                        help="the group's seeds are first-seed .. first-seed + seeds - 1 (default 0)")
    parser.add_argument("--in-process", action="store_true", help="Only the in-process training comparison.")
    parser.add_argument("--timeline", action="store_true",
                        help="print each seed's job start, end and steps after every run")
    args = parser.parse_args()
    if args.in_process:
        print(f"machine: {machine()}")
        in_process(repeats=args.repeats)
        return
    from rltrain import Client

    walls: dict[int, list[float]] = {1: [], args.pack: []}
    with running_service(workers=args.workers) as service, Client(service.url, api_key=KEY) as client:
        for repeat in range(args.repeats):
            for pack in (1, args.pack) if repeat % 2 == 0 else (args.pack, 1):
                wall, status, best = group_wall(client, args.seeds, pack, args.timeline, args.first_seed)
                walls[pack].append(wall)
                solved = sum(1 for b in best if b is not None and b >= 475.0)
                print(f"repeat {repeat}: pack {pack}: {wall:.2f} s, {status}, {solved}/{args.seeds} seeds solved")
    separate, packed = statistics.median(walls[1]), statistics.median(walls[args.pack])
    print(f"machine: {machine()}")
    print(f"{args.seeds} PPO CartPole-v1 seeds ({args.first_seed}-{args.first_seed + args.seeds - 1}) through the "
          f"service, {args.workers} workers, to every seed solved "
          f"(or 100k steps): separate jobs median {separate:.2f} s {sorted(round(w, 2) for w in walls[1])}; "
          f"pack {args.pack}: median {packed:.2f} s {sorted(round(w, 2) for w in walls[args.pack])}; "
          f"ratio packed / separate {packed / separate:.2f} (target <= 0.5)")


if __name__ == "__main__":
    main()
