"""Timing helpers shared by the benchmarks: time-to-solve with evaluation time off the clock."""

from __future__ import annotations

import os
import platform
import time
from dataclasses import dataclass

SOLVED = 475.0


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of one process so far (Linux /proc)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@dataclass
class Run:
    """One training run: when it first solved (env steps, training seconds, wall seconds), and speed."""

    solved_at_steps: int | None
    train_seconds: float | None  # to the solving evaluation, evaluations excluded
    wall_seconds: float | None  # to the solving evaluation, evaluations included
    total_steps: int
    total_train_seconds: float

    @property
    def steps_per_second(self) -> float:
        return self.total_steps / self.total_train_seconds if self.total_train_seconds else float("nan")


class SolveClock:
    """Feed it each evaluation (steps, mean return, seconds it took); it records the first solve."""

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.eval_seconds = 0.0
        self.solved: tuple[int, float, float] | None = None
        self.steps = 0

    def on_eval(self, steps: int, mean_return: float, eval_seconds: float) -> bool:
        self.eval_seconds += eval_seconds
        self.steps = steps
        if self.solved is None and mean_return >= SOLVED:
            wall = time.perf_counter() - self.start
            self.solved = (steps, wall - self.eval_seconds, wall)
        return self.solved is not None

    def finish(self, total_steps: int) -> Run:
        wall = time.perf_counter() - self.start
        steps, train, solved_wall = self.solved if self.solved else (None, None, None)
        return Run(steps, train, solved_wall, total_steps, wall - self.eval_seconds)


def median(values: list[float | None]) -> float | None:
    """The median with an unsolved run (None) ranked slower than any solved one; None if that is the middle."""
    if not values:
        return None
    ranked = sorted(values, key=lambda v: (v is None, v or 0.0))
    middle = len(ranked) // 2
    if len(ranked) % 2:
        return ranked[middle]
    low, high = ranked[middle - 1], ranked[middle]
    return None if low is None or high is None else (low + high) / 2


def machine() -> str:
    import os

    import torch

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return (f"{cpu}, {os.cpu_count()} cores; Python {platform.python_version()}, torch {torch.__version__} "
            f"(1 thread per run)")
