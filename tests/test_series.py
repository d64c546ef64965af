"""GET /jobs/{id}/series: one metric for a chart, downsampled past max_points with each bucket's min
and max (jobs/series.py)."""

from __future__ import annotations

import numpy as np
import pytest
from sqlalchemy import func, select

from rltrain_service.db.models import METRIC_CHUNKS
from rltrain_service.jobs.events import NewEvent, append_events, supersede_metrics_after
from rltrain_service.jobs.series import downsample, read_series

from .factories import add_job, gridworld_spec


def reference(timesteps: list[int], values: list[float], max_points: int):
    """Buckets of consecutive points by a plain loop: what downsample must give."""
    n = len(values)
    if n <= max_points:
        return timesteps, values, values, values
    out: tuple[list, list, list, list] = ([], [], [], [])
    hi = 0
    for b in range(max_points):  # as SQL's NTILE: the first n % max_points buckets hold one more
        lo, hi = hi, hi + n // max_points + (1 if b < n % max_points else 0)
        chunk = values[lo:hi]
        out[0].append(timesteps[hi - 1])
        out[1].append(sum(chunk) / len(chunk))
        out[2].append(min(chunk))
        out[3].append(max(chunk))
    return out


@pytest.mark.parametrize("n,max_points", [(0, 10), (5, 10), (10, 10), (11, 10), (1000, 7), (12345, 2000)])
def test_downsample_keeps_each_buckets_mean_min_and_max(n, max_points):
    rng = np.random.default_rng(n)
    timesteps = np.cumsum(rng.integers(1, 50, n))
    values = rng.normal(size=n)
    got = downsample(timesteps, values, max_points)
    want = reference(timesteps.tolist(), values.tolist(), max_points)
    assert got.points == n and len(got.timestep) == min(n, max_points)
    assert got.timestep == want[0] and got.min == want[2] and got.max == want[3]
    assert got.value == pytest.approx(want[1])
    assert got.downsampled == (n > max_points)
    if n:
        assert min(got.min) == values.min() and max(got.max) == values.max()  # no extreme is lost


def test_series_equals_the_metrics_and_bounds_a_long_job(api, db, run_queue):
    job_id = api.post("/api/v1/jobs", json=gridworld_spec(total_episodes=60)).json()["id"]
    assert run_queue() == 1
    series = api.get(f"/api/v1/jobs/{job_id}/series", params={"metric": "return"}).json()
    metrics = api.get(f"/api/v1/jobs/{job_id}/metrics", params={"kind": "episode", "limit": 5000}).json()["data"]
    assert series["points"] == len(metrics) == 60 and not series["downsampled"]
    assert series["timestep"] == [m["timestep"] for m in metrics]
    assert series["value"] == [m["values"]["return"] for m in metrics]
    assert series["last_seq"] >= metrics[-1]["seq"]

    long_job = add_job(db, owner="alice")
    with db.write() as session:
        append_events(session, long_job.id, [
            NewEvent("metric", {"values": {"return": float(i % 97), "length": 1.0}}, kind="episode", timestep=i,
                     episode=i) for i in range(1, 200_001)])
    response = api.get(f"/api/v1/jobs/{long_job.id}/series", params={"metric": "return", "max_points": 2000})
    body = response.json()
    assert response.status_code == 200 and body["points"] == 200_000 and len(body["timestep"]) == 2000
    assert body["downsampled"] and max(body["max"]) == 96.0 and min(body["min"]) == 0.0
    assert body["timestep"][-1] == 200_000
    # The database's buckets are downsample()'s, on the stored values.
    reference = downsample(np.arange(1, 200_001), np.array([float(i % 97) for i in range(1, 200_001)]), 2000)
    assert body["timestep"] == reference.timestep and body["min"] == reference.min and body["max"] == reference.max
    assert body["value"] == pytest.approx(reference.value, rel=1e-12)


def test_series_takes_only_the_kinds_points_that_carry_the_metric_and_are_not_superseded(api, db):
    """Other kinds, episode metrics without ``return`` and superseded ones are interleaved with the points;
    the series (read from the packed copy, ``metric_chunks``) is ``downsample`` of the points alone."""
    job = add_job(db, owner="alice")
    events, timesteps, values = [], [], []
    for i in range(1, 3001):
        if i % 7 == 0:
            events.append(NewEvent("metric", {"values": {"eval_return_mean": 1.0}}, kind="eval", timestep=i, episode=i))
        elif i % 5 == 0:
            events.append(NewEvent("metric", {"values": {"length": 3.0}}, kind="episode", timestep=i, episode=i))
        else:
            events.append(NewEvent("metric", {"values": {"return": (i * 37 % 101) / 4}}, kind="episode",
                                   timestep=i, episode=i))
            timesteps.append(i)
            values.append((i * 37 % 101) / 4)
    with db.write() as session:
        append_events(session, job.id, events)
        last = append_events(session, job.id, [NewEvent("metric", {"values": {"return": 1e6}}, kind="episode",
                                                        timestep=9_999, episode=9_999)])
        assert supersede_metrics_after(session, job.id, last - 1) == 1  # as a resume past it would
    for max_points in (70, 5000):
        body = api.get(f"/api/v1/jobs/{job.id}/series", params={"metric": "return", "max_points": max_points}).json()
        want = downsample(np.array(timesteps), np.array(values), max_points)
        assert body["points"] == len(values) and body["downsampled"] == (max_points < len(values))
        assert body["timestep"] == want.timestep and body["min"] == want.min and body["max"] == want.max
        assert body["value"] == pytest.approx(want.value, rel=1e-12)
        assert body["last_seq"] == last
    empty = api.get(f"/api/v1/jobs/{job.id}/series", params={"kind": "train", "metric": "loss"}).json()
    assert empty["points"] == 0 and empty["timestep"] == [] and empty["last_seq"] == last


def test_series_refuses_bad_input_and_other_owners(api, db):
    job = add_job(db, owner="bob")
    assert api.get(f"/api/v1/jobs/{job.id}/series", params={"metric": "return"}).status_code == 404
    mine = add_job(db, owner="alice")
    assert api.get(f"/api/v1/jobs/{mine.id}/series").status_code == 422  # metric is required
    bad = api.get(f"/api/v1/jobs/{mine.id}/series", params={"metric": "return", "max_points": 1})
    assert bad.status_code == 422 and "max_points" in bad.text
    for odd in ('a"b', "nul\x00", "a b", "$[0]"):
        refused = api.get(f"/api/v1/jobs/{mine.id}/series", params={"metric": odd})
        assert refused.status_code == 422 and "metric" in refused.text
    empty = api.get(f"/api/v1/jobs/{mine.id}/series", params={"metric": "nothing"}).json()
    assert empty["points"] == 0 and empty["timestep"] == []


def test_stored_events_filter_by_type(api, run_queue):
    job_id = api.post("/api/v1/jobs", json=gridworld_spec(total_episodes=30)).json()["id"]
    assert run_queue() == 1
    every = api.get(f"/api/v1/jobs/{job_id}/events", params={"limit": 5000}).json()["data"]
    for kind in ("status", "metric", "checkpoint"):
        only = api.get(f"/api/v1/jobs/{job_id}/events", params={"limit": 5000, "type": kind}).json()["data"]
        assert only == [e for e in every if e["type"] == kind] and only
    bad = api.get(f"/api/v1/jobs/{job_id}/events", params={"type": "nonsense"})
    assert bad.status_code == 422 and "type" in bad.text


def _chunk_rows(db, job_id: str, name: str) -> int:
    with db.read() as session:
        return session.scalar(select(func.count()).select_from(METRIC_CHUNKS).where(
            METRIC_CHUNKS.c.job_id == job_id, METRIC_CHUNKS.c.name == name))


def test_the_packed_series_holds_every_append_and_drops_what_a_resume_supersedes(db):
    """One event per write (as a slow job flushes), then large writes, then a resume that supersedes
    points across chunk boundaries: the series is always the non-superseded metric events' values, in
    few rows. Values that are no finite number (a bool, a string) are no points."""
    job = add_job(db, owner="alice")
    expected: list[tuple[int, int, float]] = []  # (seq, timestep, value) of every ``return``
    for i in range(1, 1201):  # one metric event per transaction
        with db.write() as session:
            seq = append_events(session, job.id, [NewEvent(
                "metric", {"values": {"return": i / 8, "length": 2, "solved": True, "note": "x"}},
                kind="episode", timestep=i, episode=i)])
        expected.append((seq, i, i / 8))
    assert _chunk_rows(db, job.id, "return") == 3  # merged into the tail chunk up to 512 points
    assert _chunk_rows(db, job.id, "solved") == 0 and _chunk_rows(db, job.id, "note") == 0
    with db.write() as session:  # large writes: chunks of 8,192 points
        for start in range(1201, 21_201, 10_000):
            last = append_events(session, job.id, [
                NewEvent("log", {"level": "info", "message": "between"}),
                *(NewEvent("metric", {"values": {"return": float(i % 13)}}, kind="episode", timestep=i, episode=i)
                  for i in range(start, start + 10_000))])
            expected += [(last - 10_000 + 1 + k, start + k, float((start + k) % 13)) for k in range(10_000)]

    def check() -> None:
        series = read_series(db, job.id, "episode", "return", 10**9)  # every point, not bucketed
        assert series.points == len(expected)
        assert series.timestep == [t for _, t, _ in expected] and series.value == [v for _, _, v in expected]

    check()
    cut = expected[15_000][0]  # inside the second large write's first chunk
    with db.write() as session:
        marked = supersede_metrics_after(session, job.id, cut)
    assert marked == sum(1 for s, _, _ in expected if s > cut)
    expected = [p for p in expected if p[0] <= cut]
    check()
    with db.write() as session:  # the resumed attempt writes on
        seq = append_events(session, job.id, [NewEvent("metric", {"values": {"return": -1.0}}, kind="episode",
                                                       timestep=99_999, episode=99_999)])
    expected.append((seq, 99_999, -1.0))
    check()
    with db.write() as session:
        supersede_metrics_after(session, job.id, 0)  # everything: no chunk left
    assert _chunk_rows(db, job.id, "return") == 0 and _chunk_rows(db, job.id, "length") == 0
