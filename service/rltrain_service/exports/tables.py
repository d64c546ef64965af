"""A job's metrics as CSV or JSON lines, and a group's curves as CSV, produced a page at a time.

JSON lines: one Metric per line, exactly as ``GET /jobs/{id}/metrics`` lists them. CSV: one row per
metric with the columns ``seq, kind, timestep, episode, time`` (and ``superseded`` when those are
included) and then one column per value name (the
union over the exported metrics, sorted; a metric without that value leaves the cell empty). Floats are
written with ``repr``, so they read back exactly.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Iterable, Iterator
from typing import Any

from pydantic_core import to_jsonable_python

from rltrain_service.db.engine import Database
from rltrain_service.db.models import Event
from rltrain_service.jobs.events import events_after, metric_public

PAGE = 5000
METRIC_COLUMNS = ["seq", "kind", "timestep", "episode", "time"]
CURVE_COLUMNS = ["metric", "kind", "timestep", "n_seeds", "mean", "std", "median", "iqm", "iqm_ci_low", "iqm_ci_high"]


def metric_pages(db: Database, job_id: str, kind: str | None, include_superseded: bool) -> Iterator[list[Event]]:
    """The job's metrics in seq order, a page (one short read transaction) at a time."""
    after = 0
    while True:
        with db.read() as session:
            page = events_after(session, job_id, after, PAGE, type_="metric", kind=kind,
                                include_superseded=include_superseded)
        if not page:
            return
        yield page
        if len(page) < PAGE:
            return
        after = page[-1].seq


def _listed(event: Event) -> dict[str, Any]:
    """A metric as ``/metrics`` lists it (``superseded`` always present)."""
    return {**metric_public(event), "superseded": bool(event.superseded)}


def metrics_jsonl(db: Database, job_id: str, kind: str | None, include_superseded: bool) -> Iterator[bytes]:
    for page in metric_pages(db, job_id, kind, include_superseded):
        yield "".join(json.dumps(to_jsonable_python(_listed(e)), allow_nan=False) + "\n" for e in page).encode()


def _cell(value: Any) -> Any:
    return repr(value) if isinstance(value, float) else value


def _csv(rows: Iterable[list[Any]]) -> bytes:
    out = io.StringIO()
    csv.writer(out, lineterminator="\n").writerows(rows)
    return out.getvalue().encode()


def metrics_csv(db: Database, job_id: str, kind: str | None, include_superseded: bool) -> Iterator[bytes]:
    """Two passes over the metrics: the value names first (the header), then the rows."""
    names: set[str] = set()
    for page in metric_pages(db, job_id, kind, include_superseded):
        for event in page:
            names.update(event.data.get("values", {}))
    columns = sorted(names)
    flag = ["superseded"] if include_superseded else []
    yield _csv([METRIC_COLUMNS + flag + columns])
    for page in metric_pages(db, job_id, kind, include_superseded):
        rows = []
        for event in page:
            metric = _listed(event)
            values = metric["values"]
            rows.append([metric["seq"], metric["kind"], metric["timestep"], metric["episode"],
                         to_jsonable_python(metric["time"])] + ([str(metric["superseded"]).lower()] if flag else [])
                        + [_cell(values.get(name, "")) for name in columns])
        yield _csv(rows)


def curves_csv(curves: dict[str, dict[str, Any] | None]) -> bytes:
    """A group's curves (``GroupPublic.curves``), one row per metric and grid point; empty cells where a
    gap leaves too few seeds."""
    rows: list[list[Any]] = [CURVE_COLUMNS]
    for name, curve in curves.items():
        if curve is None:
            continue
        for i, timestep in enumerate(curve["timestep"]):
            stats = [curve[column][i] for column in CURVE_COLUMNS[4:]]
            rows.append([name, curve["kind"], _cell(timestep), curve["n_seeds"][i]]
                        + ["" if value is None else _cell(value) for value in stats])
    return _csv(rows)
