"""One command for every benchmark: ``python -m bench.run [--seeds 5] [--write docs/benchmarks.md]``.

Trains our PPO and DQN and Stable-Baselines3's PPO and DQN (RL Zoo hyperparameters) on CartPole-v1,
seed by seed side by side in this process; then our A2C, REINFORCE and q_learning; then the same PPO job
through a running service with 10 WebSocket subscribers against in-process. Needs the `bench` extra
(stable-baselines3). Prints a markdown report; ``--write`` also saves it.
"""

from __future__ import annotations

import argparse
import datetime as dt
import gc
import statistics

from bench import agents as A
from bench import service as S
from bench.common import machine, median


def fmt(value, digits=1):
    return "—" if value is None else f"{value:,.{digits}f}"


def table_row(name, runs, budget):
    steps = [r.solved_at_steps for r in runs]
    return {
        "name": name,
        "solved": sum(s is not None for s in steps),
        "steps": median(steps),
        "train": median([r.train_seconds for r in runs]),
        "wall": median([r.wall_seconds for r in runs]),
        "sps": statistics.median(r.steps_per_second for r in runs),
        "per_seed": ", ".join("—" if r.solved_at_steps is None
                              else f"{r.solved_at_steps // 1000}k/{r.train_seconds:.1f}s" for r in runs),
        "budget": budget,
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--write", default=None, help="also write the report to this file")
    parser.add_argument("--skip-service", action="store_true")
    parser.add_argument("--service-only", action="store_true", help="only the service-overhead measurement")
    parser.add_argument("--service-repeats", type=int, default=3, help="runs per seed through the service")
    args = parser.parse_args()
    seeds = list(range(args.seeds))
    A.torch_single_thread()
    lines = [
        f"# Benchmarks ({dt.date.today().isoformat()})",
        "",
        f"Machine: {machine()}. Command: `python -m bench.run --seeds {args.seeds}"
        + (" --service-only" if args.service_only else "")
        + (f" --service-repeats {args.service_repeats}" if args.service_repeats != 3 else "") + "`.",
        "",
    ]
    if not args.service_only:
        lines += agents_report(seeds)
    if not args.skip_service:
        lines += service_report(seeds, args.service_repeats)
    report = "\n".join(lines) + "\n"
    print(report)
    if args.write:
        with open(args.write, "w") as f:
            f.write(report)


def agents_report(seeds: list[int]) -> list[str]:
    """Ours and SB3 side by side on CartPole, then our other agents; the report's lines."""
    runs: dict[str, list] = {"ours ppo": [], "sb3 ppo": [], "ours dqn": [], "sb3 dqn": []}
    for seed in seeds:  # side by side: each seed runs every contender before the next seed
        runs["ours ppo"].append(A.ours("ppo", seed, 100_000)[0])
        runs["sb3 ppo"].append(A.sb3("ppo", seed, 100_000))
        runs["ours dqn"].append(A.ours("dqn", seed, 100_000)[0])
        runs["sb3 dqn"].append(A.sb3("dqn", seed, 100_000))
        print(f"seed {seed}: " + "; ".join(f"{k} {v[-1].solved_at_steps} steps {fmt(v[-1].train_seconds, 2)} s"
                                           for k, v in runs.items()), flush=True)
    rows = [table_row(k, v, 100_000) for k, v in runs.items()]
    others = {
        "ours a2c": ([A.ours("a2c", s, 200_000)[0] for s in seeds], 200_000),
        "ours reinforce": ([A.ours("reinforce", s, 500_000, eval_every=10_000)[0] for s in seeds], 500_000),
    }
    rows += [table_row(k, v, b) for k, (v, b) in others.items()]
    print("a2c/reinforce:", [(r["name"], r["solved"], r["steps"], r["train"]) for r in rows[-2:]], flush=True)
    pendulum = [A.ours("ppo", s, 200_000, env="Pendulum-v1", stop=-400.0, eval_every=10_000)[1] for s in seeds]
    grid = [A.q_learning_gridworld(s) for s in seeds]
    binned = [A.q_learning_cartpole(s) for s in seeds]
    print("pendulum, gridworld, binned cartpole:", [max((m for _, m in h.episodes_at_eval), default=None)
                                                    for h in pendulum], grid, binned, flush=True)

    lines = [
        "CartPole-v1, time to the first evaluation (20 deterministic episodes, separate env, every 2,500 steps)",
        "with a mean return >= 475. Medians over seeds; training seconds exclude evaluation time, wall seconds",
        "include it. SB3 = Stable-Baselines3 with RL Zoo hyperparameters, run in the same process, seed by seed.",
        "",
        "| run | solved | env steps | training s | wall s | env steps/s | per seed (steps/training s) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['name']} | {r['solved']}/{len(seeds)} within {r['budget'] // 1000}k | "
                     f"{fmt(r['steps'], 0)} | {fmt(r['train'], 2)} | {fmt(r['wall'], 2)} | {fmt(r['sps'], 0)} | "
                     f"{r['per_seed']} |")
    by = {r["name"]: r for r in rows}
    lines += ["", "Ratios ours / SB3 (medians; below 1 is faster):", ""]
    for agent in ("ppo", "dqn"):
        o, p = by[f"ours {agent}"], by[f"sb3 {agent}"]
        ratio = lambda a, b: fmt(a / b, 2) if a is not None and b else "—"  # noqa: E731
        lines.append(f"- {agent}: training time {ratio(o['train'], p['train'])}, "
                     f"wall time {ratio(o['wall'], p['wall'])}, env steps {ratio(o['steps'], p['steps'])}, "
                     f"throughput {ratio(o['sps'], p['sps'])}x")
    best_pendulum = [max((m for _, m in h.episodes_at_eval), default=None) for h in pendulum]
    lines += [
        "",
        "Other agents:",
        "",
        "- PPO on Pendulum-v1 (200k steps): best evaluation mean per seed "
        f"{', '.join(fmt(b) for b in best_pendulum)} (target > -400).",
        f"- q_learning on GridWorld-v0: training episodes until the greedy policy is optimal, per seed: "
        f"{', '.join(str(g) for g in grid)} (target <= 300).",
        f"- q_learning on binned CartPole-v1 (5,000 episodes): first episode where the mean of the last 100 "
        f"training returns >= 475, per seed: {', '.join(str(b[0]) for b in binned)}; best 100-episode mean "
        f"{', '.join(fmt(b[1]) for b in binned)}.",
    ]
    return lines


def service_report(seeds: list[int], repeats: int) -> list[str]:
    """The same PPO job through a running service and in-process; the report's lines."""
    lines: list[str] = []
    service, local = [], []
    # What a worker does before its first job (worker/processes.py), done here for the in-process side:
    # everything alive now (torch, SB3, the runs above) leaves the cyclic collector's view, so the
    # in-process runs do not pay for scanning this process's leftovers and the comparison is even.
    gc.collect()
    gc.freeze()
    with S.running_service() as running:
        # One running service, jobs one after another; each service run alternates with the same job
        # in-process, so drifts in the machine's speed hit both sides alike.
        for rep in range(repeats):
            for seed in seeds:
                service.append(S.through_service(running, seed))
                local.append(S.in_process(seed))
                print(f"service seed {seed} ({rep + 1}/{repeats}): {service[-1][0]:.2f} s vs "
                      f"in-process {local[-1][0]:.2f} s", flush=True)
    ratios = [s[0] / x[0] for s, x in zip(service, local, strict=True)]
    # CPU seconds of the worker process against those of the in-process run: the worker's own extra work
    # (database writes, checkpoints, heartbeats) without the waiting. On a VM whose speed drifts this
    # scatters about as much as wall time does (docs/benchmarks.md).
    cpu_ratios = [s[2]["workers"] / x[1] for s, x in zip(service, local, strict=True)]
    cpu = {name: statistics.median(s[2][name] for s in service) for name in service[0][2]}
    lines += [
        "",
        f"Through the service (`rltrain serve --workers 1`, submit -> terminal event, {S.SUBSCRIBERS} WebSocket",
        "subscribers attached) against the same PPO job in-process (evaluations included on both sides),",
        f"wall seconds, seeds {seeds[0]}-{seeds[-1]} {repeats} times over, service and in-process"
        " alternating:",
        "",
        f"- service: {', '.join(fmt(s[0], 2) for s in service)}; "
        f"in-process: {', '.join(fmt(x[0], 2) for x in local)}.",
        f"- ratio per run: {', '.join(fmt(r, 3) for r in ratios)}; median {fmt(statistics.median(ratios), 3)}; "
        f"sum of service seconds / sum of in-process seconds "
        f"{fmt(sum(s[0] for s in service) / sum(x[0] for x in local), 3)}.",
        f"- CPU seconds, worker process / in-process run, per run: {', '.join(fmt(r, 3) for r in cpu_ratios)}; "
        f"median {fmt(statistics.median(cpu_ratios), 3)}.",
        f"- every subscriber saw at least {min(s[1] for s in service)} events; CPU seconds per job (median): "
        + ", ".join(f"{name} {fmt(value, 2)}" for name, value in cpu.items()) + ".",
    ]
    return lines


if __name__ == "__main__":
    main()
