"""One metric of one job as a series for a chart, downsampled to a bounded number of points that keep
each bucket's min and max (as W&B's charts do), so the page of a million-step job loads as fast as a
short one's. ``downsample`` makes the buckets (``tests/test_series.py`` holds it to a plain loop);
``read_series`` uses it on SQLite and makes the same buckets in SQL on PostgreSQL (tested equal).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import Select, func, select

from rltrain_service.db.engine import Database
from rltrain_service.db.models import EVENTS


@dataclass(frozen=True)
class Series:
    timestep: list[int]
    value: list[float]  # the point itself, or its bucket's mean when downsampled
    min: list[float]
    max: list[float]
    points: int  # how many points the metric has in all
    last_seq: int  # the newest event read: follow the job's events after it for what comes next

    @property
    def downsampled(self) -> bool:
        return len(self.timestep) < self.points


def read_series(db: Database, job_id: str, kind: str, metric: str, max_points: int) -> Series:
    """``metric`` of the job's ``kind`` metrics (superseded ones left out), at most ``max_points`` long.

    PostgreSQL buckets in the database (``NTILE`` over the points in order, then one row per bucket), so
    only the buckets travel over the wire. SQLite, in this process, hands over the points and numpy
    buckets them (``downsample``): SQLite's window function and ``GROUP BY`` cost more than the rows
    (0.35 s against 0.50 s for 200k points here, docs/benchmarks.md). ``tests/test_series.py`` holds
    both equal to ``downsample``."""
    events = EVENTS.c
    # One JSON path (a path of two steps makes SQLite re-serialise each row's values object).
    value = events.data[("values", metric)].as_float().label("value")
    points = (select(events.seq, events.timestep, value)
              .where(events.job_id == job_id, events.type == "metric", events.kind == kind,
                     events.superseded.is_(False)))
    with db.read() as session:
        connection = session.connection()
        last_seq = session.scalar(select(func.max(events.seq)).where(events.job_id == job_id)) or 0
        if connection.dialect.name == "sqlite":
            in_order = points.with_only_columns(events.timestep, value).order_by(events.seq)
            # The driver's own rows (plain tuples): numpy reads 200k of them ~15 times faster than Rows.
            return _downsampled_rows(connection.execute(in_order).cursor.fetchall(), max_points, last_seq)
        rows = connection.execute(_bucketed(points.subquery(), max_points)).fetchall()
    return Series([int(r[0]) for r in rows], [float(r[1]) for r in rows], [float(r[2]) for r in rows],
                  [float(r[3]) for r in rows], sum(int(r[4]) for r in rows), last_seq)


def _bucketed(points: Any, max_points: int) -> Select[Any]:
    """``downsample``'s buckets in SQL: each bucket's last timestep, mean, min, max and size, in order."""
    numbered = (select(points.c.timestep, points.c.value,
                       func.ntile(max_points).over(order_by=points.c.seq).label("bucket"))
                .where(points.c.value.is_not(None))
                .subquery())
    return (select(func.max(numbered.c.timestep), func.avg(numbered.c.value), func.min(numbered.c.value),
                   func.max(numbered.c.value), func.count())
            .group_by(numbered.c.bucket)
            .order_by(numbered.c.bucket))


def _downsampled_rows(rows: Sequence[Any], max_points: int, last_seq: int) -> Series:
    """``downsample`` of (timestep, value) rows in order; a row without the metric (value NULL) is no
    point. (Stored metric values are finite JSON numbers, so NaN marks only the missing ones.)"""
    table = np.array(rows, dtype=np.float64).reshape(-1, 2)
    present = ~np.isnan(table[:, 1])
    return downsample(table[present, 0].astype(np.int64), table[present, 1], max_points, last_seq)


def downsample(timesteps: np.ndarray, values: np.ndarray, max_points: int, last_seq: int = 0) -> Series:
    """At most ``max_points`` points: all of them when they fit, else ``max_points`` buckets of
    consecutive points, each at its last timestep with its mean, min and max. As SQL's ``NTILE``: with
    n points, every bucket holds n // max_points of them and the first n % max_points one more."""
    n = len(values)
    if n <= max_points:
        listed = values.tolist()
        return Series(timesteps.tolist(), listed, listed, listed, n, last_seq)
    size, extra = divmod(n, max_points)
    sizes = np.full(max_points, size, dtype=np.int64)
    sizes[:extra] += 1
    ends = np.cumsum(sizes)
    starts = ends - sizes
    sums = np.add.reduceat(values, starts)
    return Series(timesteps[ends - 1].tolist(), (sums / sizes).tolist(),
                  np.minimum.reduceat(values, starts).tolist(), np.maximum.reduceat(values, starts).tolist(),
                  n, last_seq)
