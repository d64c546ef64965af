"""A group's statistics over its seeds: curves on a common timestep grid and a final-performance table.

What RL papers report over seeds (Agarwal et al., "Deep RL at the Edge of the Statistical Precipice",
NeurIPS 2021): the mean, the standard deviation and the median, the interquartile mean (IQM: the mean of
the middle 50 % of seeds, ``scipy.stats.trim_mean(x, 0.25)``) and a 95 % bootstrap confidence interval
of the IQM. The interval is a percentile bootstrap over seeds: seeds are drawn with replacement and the
IQM of each draw is taken. With one environment per group this is the stratified bootstrap of the paper
(one stratum); ``tests/test_groups.py`` holds it to ``rliable`` on fixed arrays. The draws are seeded,
so the same data give the same interval.

Each seed's curve is interpolated linearly onto the grid between its first and last point, never past
them. A grid point counts when at least ``min_seed_fraction`` of the seeds with data cover it; the curve
is cut where fewer remain (and says where and why).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

IQM_CUT = 0.25
CI_SIZE = 0.95
BOOTSTRAP_REPS = 2000
BOOTSTRAP_SEED = 0


def iqm(values: np.ndarray, axis: int | None = None) -> np.ndarray | float:
    """The interquartile mean: the mean of the middle 50 % of ``values`` (along ``axis``)."""
    # Imported here: scipy.stats costs every API process most of a second of start-up, for group views only
    # (tests/test_startup.py).
    from scipy.stats import trim_mean

    return trim_mean(values, IQM_CUT, axis=axis)


def iqm_interval(values: np.ndarray, reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED) -> tuple[float, float]:
    """The 95 % percentile-bootstrap interval of the IQM of ``values`` (one number per seed)."""
    values = np.asarray(values, dtype=float)
    if values.size == 1:
        return float(values[0]), float(values[0])
    rng = np.random.default_rng(seed)
    draws = values[rng.integers(0, values.size, size=(reps, values.size))]
    estimates = np.asarray(iqm(draws, axis=1))
    tail = (1 - CI_SIZE) / 2 * 100
    low, high = np.percentile(estimates, [tail, 100 - tail])
    return float(low), float(high)


@dataclass(frozen=True)
class Summary:
    """Aggregates of one number per seed."""

    n: int
    mean: float
    std: float
    median: float
    iqm: float
    iqm_ci_low: float
    iqm_ci_high: float

    @classmethod
    def of(cls, values: Sequence[float] | np.ndarray, reps: int = BOOTSTRAP_REPS) -> Summary:
        x = np.asarray(values, dtype=float)
        low, high = iqm_interval(x, reps)
        return cls(n=int(x.size), mean=float(x.mean()), std=float(x.std()), median=float(np.median(x)),
                   iqm=float(iqm(x)), iqm_ci_low=low, iqm_ci_high=high)


@dataclass(frozen=True)
class Series:
    """One seed's values of a metric, in timestep order."""

    timesteps: np.ndarray
    values: np.ndarray

    @classmethod
    def of(cls, points: Sequence[tuple[int, float]]) -> Series:
        """From (timestep, value) pairs; of pairs at the same timestep the last is kept."""
        by_step: dict[int, float] = {}
        for step, value in points:
            by_step[int(step)] = float(value)
        steps = sorted(by_step)
        return cls(np.asarray(steps, dtype=float), np.asarray([by_step[s] for s in steps], dtype=float))

    def on(self, grid: np.ndarray) -> np.ndarray:
        """The values interpolated onto ``grid``; NaN outside this seed's first and last timestep."""
        out = np.interp(grid, self.timesteps, self.values)
        out[(grid < self.timesteps[0]) | (grid > self.timesteps[-1])] = np.nan
        return out


@dataclass(frozen=True)
class Curve:
    timestep: list[float]
    n_seeds: list[int]
    # None where a gap inside the span leaves too few seeds (JSON has no NaN)
    mean: list[float | None]
    std: list[float | None]
    median: list[float | None]
    iqm: list[float | None]
    iqm_ci_low: list[float | None]
    iqm_ci_high: list[float | None]
    seeds_with_data: int
    min_seeds: int
    cut_at: float | None  # the grid ends here because fewer than ``min_seeds`` seeds reach further
    note: str | None


def curve(series: Sequence[Series], points: int, min_seed_fraction: float, reps: int = BOOTSTRAP_REPS) -> Curve | None:
    """The aggregate curve of ``series`` on ``points`` evenly spaced timesteps, or None without data."""
    series = [s for s in series if s.timesteps.size]
    if not series:
        return None
    start = min(float(s.timesteps[0]) for s in series)
    end = max(float(s.timesteps[-1]) for s in series)
    grid = np.linspace(start, end, points) if end > start else np.asarray([start])
    table = np.vstack([s.on(grid) for s in series])  # seeds x grid points
    covered = (~np.isnan(table)).sum(axis=0)
    needed = max(1, math.ceil(min_seed_fraction * len(series)))
    enough = np.flatnonzero(covered >= needed)
    out: dict[str, list[float | None]] = {k: [] for k in ("mean", "std", "median", "iqm", "iqm_ci_low", "iqm_ci_high")}
    if enough.size == 0:
        return Curve([], [], [], [], [], [], [], [], len(series), needed, None,
                     f"no timestep is covered by {needed} of the {len(series)} seeds")
    first, last = int(enough[0]), int(enough[-1])
    kept = range(first, last + 1)
    for i in kept:
        column = table[:, i]
        column = column[~np.isnan(column)]
        if column.size < needed:  # a gap inside the span (a seed that ends before another starts)
            for values in out.values():
                values.append(None)
            continue
        summary = Summary.of(column, reps)
        for name, values in out.items():
            values.append(getattr(summary, name))
    cut_at = float(grid[last]) if last < grid.size - 1 else None
    note = None
    if cut_at is not None:
        note = (f"cut at timestep {cut_at:.0f}: fewer than {needed} of the {len(series)} seeds "
                f"(min_seed_fraction {min_seed_fraction}) have data beyond it")
    return Curve(timestep=[float(grid[i]) for i in kept], n_seeds=[int(covered[i]) for i in kept],
                 seeds_with_data=len(series), min_seeds=needed, cut_at=cut_at, note=note, **out)
