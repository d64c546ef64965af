"""Each metric of a job's metric events, kept as packed arrays beside the events: what charts read.

A 200k-episode job's ``return`` is 200k event rows, and reading them back (each row's JSON, then a
Python tuple per point) took GET /series 0.23 s here before it could bucket them. The same points as
``metric_chunks`` rows, each holding the seqs, timesteps and values of many consecutive points as
little-endian int64 / int64 / float64 arrays, read back in a few hundred rows and
``numpy.frombuffer`` (docs/benchmarks.md, thirteenth session).

They are derived data, like an index, and change only with the events, in the same transaction:

- ``append`` (called by ``events.append_events``) adds the numeric values of new metric events that
  have a kind and a timestep: into the series' last chunk while that holds fewer than
  ``MERGE_BELOW`` points (so a job that writes its metrics one event at a time still reads back in
  few rows), else as new chunks of at most ``CHUNK_POINTS``;
- ``supersede_after`` (called where a resumed attempt marks what an earlier one wrote past its
  checkpoint superseded: ``queue.record_resume``) drops those points;
- ``read`` gives one series, in seq order.

A series holds exactly the job's non-superseded metric events of its kind that carry the metric as a
number (``tests/test_series.py`` holds it equal to the events, on SQLite and PostgreSQL); migration
0011 built the chunks of the events stored before it.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable
from typing import Any

import numpy as np
from sqlalchemy import bindparam, case, delete, insert, select, update
from sqlalchemy.orm import Session

from rltrain_service.db.models import METRIC_CHUNKS

#: The most points one chunk row holds (3 x 8 bytes each: 196 KiB of arrays at most).
CHUNK_POINTS = 8192
#: A series' last chunk with fewer points than this takes the next ones in (rewritten), so small appends
#: do not leave one row per point.
MERGE_BELOW = 512

_SEQ = np.dtype("<i8")
_TIMESTEP = np.dtype("<i8")
_VALUE = np.dtype("<f8")

Point = tuple[int, int, float]  # (seq, timestep, value)


# Built once: ``append`` runs in every metric write of a worker, which holds SQLite's one write lock, and
# building its statements (a few per series, a dozen series per flush) cost more than running them: a
# 60-event flush 3.1-3.3 ms here before, of which this function about 1.7 (docs/benchmarks.md, eighteenth
# session). The series' last chunk is read with its arrays only when it is short enough to take more.
_C = METRIC_CHUNKS.c
# (not named as columns: an update's own SET parameters take those names)
_SERIES = ((_C.job_id == bindparam("series_job")) & (_C.kind == bindparam("series_kind"))
           & (_C.name == bindparam("series_name")))
_TAIL = (select(_C.first_seq, _C.points,
                *(case((_C.points < MERGE_BELOW, column)).label(column.name)
                  for column in (_C.seqs, _C.timesteps, _C.metric_values)))
         .where(_SERIES).order_by(_C.first_seq.desc()).limit(1))
_EXTEND_TAIL = (update(METRIC_CHUNKS).where(_SERIES, _C.first_seq == bindparam("tail_first_seq"))
                .values(last_seq=bindparam("new_last_seq"), points=bindparam("new_points"),
                        seqs=bindparam("new_seqs"), timesteps=bindparam("new_timesteps"),
                        metric_values=bindparam("new_values")))
_ADD = insert(METRIC_CHUNKS)


def append(session: Session, job_id: str, points: dict[tuple[str, str], list[Point]]) -> None:
    """Add each series' new points (in seq order, after every point it holds) to the job's chunks."""
    for (kind, name), new in points.items():
        series = {"series_job": job_id, "series_kind": kind, "series_name": name}
        seqs, timesteps, values = (np.asarray(part, dtype=dtype) for part, dtype in
                                   zip(zip(*new, strict=True), (_SEQ, _TIMESTEP, _VALUE), strict=True))
        tail = session.execute(_TAIL, series).first()
        if tail is not None and tail.points < MERGE_BELOW:  # a short tail takes what fits: its bytes, then ours
            take = min(CHUNK_POINTS - tail.points, len(seqs))
            session.execute(_EXTEND_TAIL, {
                **series, "tail_first_seq": tail.first_seq, "new_last_seq": int(seqs[take - 1]),
                "new_points": tail.points + take, "new_seqs": tail.seqs + seqs[:take].tobytes(),
                "new_timesteps": tail.timesteps + timesteps[:take].tobytes(),
                "new_values": tail.metric_values + values[:take].tobytes()})
            seqs, timesteps, values = seqs[take:], timesteps[take:], values[take:]
        if len(seqs):
            session.execute(_ADD, [{"job_id": job_id, "kind": kind, "name": name,
                                    **_row(seqs[i:i + CHUNK_POINTS], timesteps[i:i + CHUNK_POINTS],
                                           values[i:i + CHUNK_POINTS])}
                                   for i in range(0, len(seqs), CHUNK_POINTS)])


def supersede_after(session: Session, job_id: str, seq: int) -> None:
    """Drop the job's points after ``seq`` (their metric events were marked superseded)."""
    columns = METRIC_CHUNKS.c
    session.execute(delete(METRIC_CHUNKS).where(columns.job_id == job_id, columns.first_seq > seq))
    cut = session.execute(
        select(columns.kind, columns.name, columns.first_seq, columns.seqs, columns.timesteps, columns.metric_values)
        .where(columns.job_id == job_id, columns.last_seq > seq)
    ).all()
    for row in cut:  # each holds a point at or before ``seq`` (the others went above)
        seqs, timesteps, values = _decode(row.seqs, row.timesteps, row.metric_values)
        keep = seqs <= seq
        session.execute(update(METRIC_CHUNKS).where(
            columns.job_id == job_id, columns.kind == row.kind, columns.name == row.name,
            columns.first_seq == row.first_seq).values(**_row(seqs[keep], timesteps[keep], values[keep])))


def read(session: Session, job_id: str, kind: str, name: str) -> tuple[np.ndarray, np.ndarray]:
    """One series' timesteps (int64) and values (float64), in seq order."""
    columns = METRIC_CHUNKS.c
    rows = session.execute(
        select(columns.timesteps, columns.metric_values)
        .where(columns.job_id == job_id, columns.kind == kind, columns.name == name)
        .order_by(columns.first_seq)
    ).all()
    timesteps = [np.frombuffer(row.timesteps, dtype=_TIMESTEP) for row in rows]
    values = [np.frombuffer(row.metric_values, dtype=_VALUE) for row in rows]
    return (np.concatenate([np.zeros(0, dtype=_TIMESTEP), *timesteps]).astype(np.int64, copy=False),
            np.concatenate([np.zeros(0, dtype=_VALUE), *values]).astype(np.float64, copy=False))


def _row(seqs: np.ndarray, timesteps: np.ndarray, values: np.ndarray) -> dict[str, Any]:
    """The columns of a chunk holding these points (at least one)."""
    return {"first_seq": int(seqs[0]), "last_seq": int(seqs[-1]), "points": len(seqs),
            "seqs": seqs.astype(_SEQ, copy=False).tobytes(),
            "timesteps": timesteps.astype(_TIMESTEP, copy=False).tobytes(),
            "metric_values": values.astype(_VALUE, copy=False).tobytes()}


def _decode(seqs: bytes, timesteps: bytes, metric_values: bytes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return (np.frombuffer(seqs, dtype=_SEQ), np.frombuffer(timesteps, dtype=_TIMESTEP),
            np.frombuffer(metric_values, dtype=_VALUE))


def group_points(events: Iterable[tuple[int, str | None, int | None, dict[str, Any]]]
                 ) -> dict[tuple[str, str], list[Point]]:
    """The chart points of (seq, kind, timestep, values) metric events, by (kind, name) series, in the
    events' order: each finite number among an event's values (booleans and anything else are no points);
    none of an event without a kind or a timestep."""
    grouped: dict[tuple[str, str], list[Point]] = defaultdict(list)
    for seq, kind, timestep, values in events:
        if kind is None or timestep is None:
            continue
        for name, value in values.items():
            if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
                grouped[(kind, name)].append((seq, int(timestep), float(value)))
    return grouped
