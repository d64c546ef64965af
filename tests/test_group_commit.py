"""Group commit (db/combine.py): writes waiting for SQLite's writer at one moment share one transaction,
each in a savepoint of its own, on a real SQLite file with real threads."""

from __future__ import annotations

import sqlite3
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest
from sqlalchemy import func, select
from sqlalchemy.exc import OperationalError

from rltrain_service.db.engine import Database
from rltrain_service.db.migrate import upgrade_to_head
from rltrain_service.db.models import Event, Job
from rltrain_service.jobs.resolve import resolve_job
from rltrain_service.jobs.store import add_queued, create_job, new_job_row
from rltrain_service.settings import Settings
from rltrain_service.spec import JobCreate

from .factories import gridworld_spec


@pytest.fixture
def sqlite_db(tmp_path):
    url = f"sqlite:///{tmp_path / 'rltrain.db'}"
    upgrade_to_head(url)
    handle = Database(url, lock_timeout=2.0)
    yield handle
    handle.dispose()


def _spec():
    request = JobCreate.model_validate(gridworld_spec())
    return request, resolve_job(request, Settings())


def _insert(job):
    def work(session):
        add_queued(session, job)
        return job.id
    return work


def _count(db, model) -> int:
    with db.read() as session:
        return session.scalar(select(func.count()).select_from(model)) or 0


def _wait_for_queued(db, n: int) -> None:
    deadline = time.monotonic() + 10
    while len(db.combiner._queued) < n:
        assert time.monotonic() < deadline, "the writes did not queue"
        time.sleep(0.005)


def test_writes_that_wait_together_share_one_transaction_and_each_gets_its_own_result(sqlite_db):
    _, spec = _spec()
    jobs = [new_job_row(spec, owner="alice") for _ in range(10)]
    before = sqlite_db.combiner.batches
    with ThreadPoolExecutor(10) as pool:
        with sqlite_db.write():  # the writer is busy: the first write leads and waits, the rest queue
            first = pool.submit(sqlite_db.write_combined, _insert(jobs[0]))
            while sqlite_db.combiner.batches == before:
                time.sleep(0.005)
            rest = [pool.submit(sqlite_db.write_combined, _insert(job)) for job in jobs[1:]]
            _wait_for_queued(sqlite_db, 9)
        results = [first.result(10), *(f.result(10) for f in rest)]
    assert results == [job.id for job in jobs]
    assert sqlite_db.combiner.batches - before == 2  # the leader's own, then the nine that queued behind it
    assert _count(sqlite_db, Job) == 10 and _count(sqlite_db, Event) == 10  # a job and its first event each


def test_a_write_that_fails_rolls_back_alone_and_its_caller_gets_the_error(sqlite_db):
    _, spec = _spec()
    good = [new_job_row(spec, owner="alice") for _ in range(4)]

    def failing(session):
        add_queued(session, new_job_row(spec, owner="alice"))
        session.flush()
        raise ValueError("refused")

    with ThreadPoolExecutor(5) as pool:
        with sqlite_db.write():
            leader = pool.submit(sqlite_db.write_combined, _insert(good[0]))
            while sqlite_db.combiner.batches == 0:
                time.sleep(0.005)
            futures = [pool.submit(sqlite_db.write_combined, _insert(good[1])),
                       pool.submit(sqlite_db.write_combined, failing),
                       *(pool.submit(sqlite_db.write_combined, _insert(job)) for job in good[2:])]
            _wait_for_queued(sqlite_db, 4)
        assert leader.result(10) == good[0].id
        with pytest.raises(ValueError, match="refused"):
            futures[1].result(10)
        assert [futures[0].result(10), *(f.result(10) for f in futures[2:])] == [j.id for j in good[1:]]
    assert sqlite_db.combiner.batches == 2
    with sqlite_db.read() as session:
        assert set(session.scalars(select(Job.id))) == {job.id for job in good}
    assert _count(sqlite_db, Event) == 4


def test_when_the_shared_transaction_fails_every_caller_gets_the_error_and_nothing_is_committed(sqlite_db, tmp_path):
    _, spec = _spec()
    jobs = [new_job_row(spec, owner="alice") for _ in range(3)]
    # Another process's writer holds SQLite's lock for longer than the lock timeout (2 s).
    holder = sqlite3.connect(tmp_path / "rltrain.db", isolation_level=None)
    holder.execute("BEGIN IMMEDIATE")
    try:
        with ThreadPoolExecutor(3) as pool:
            with sqlite_db.write():  # so that the second and third wait together behind the first
                futures = [pool.submit(sqlite_db.write_combined, _insert(jobs[0]))]
                while sqlite_db.combiner.batches == 0:
                    time.sleep(0.005)
                futures += [pool.submit(sqlite_db.write_combined, _insert(job)) for job in jobs[1:]]
                _wait_for_queued(sqlite_db, 2)
            for future in futures:
                with pytest.raises(OperationalError, match="locked"):
                    future.result(30)
    finally:
        holder.execute("ROLLBACK")
        holder.close()
    assert _count(sqlite_db, Job) == 0


def test_a_write_that_cannot_join_a_batch_in_time_gives_up_as_a_plain_write_would(sqlite_db):
    _, spec = _spec()
    release = threading.Event()

    def slow(session):  # a batch that holds the writer past the other caller's lock timeout
        release.wait(10)

    with ThreadPoolExecutor(2) as pool:
        leader = pool.submit(sqlite_db.write_combined, slow)
        while sqlite_db.combiner.batches == 0:
            time.sleep(0.005)
        started = time.monotonic()
        waiting = pool.submit(sqlite_db.write_combined, _insert(new_job_row(spec, owner="alice")))
        with pytest.raises(OperationalError, match="locked"):
            waiting.result(10)
        assert 1.5 < time.monotonic() - started < 5
        release.set()
        leader.result(10)
    assert _count(sqlite_db, Job) == 0 and sqlite_db.combiner._queued == []


def test_two_submissions_with_one_idempotency_key_in_one_batch_give_one_job(sqlite_db):
    request, spec = _spec()
    with ThreadPoolExecutor(3) as pool:
        with sqlite_db.write():
            blocker = pool.submit(sqlite_db.write_combined, lambda session: None)
            while sqlite_db.combiner.batches == 0:
                time.sleep(0.005)
            futures = [pool.submit(create_job, sqlite_db, request, spec, owner="alice", idempotency_key="k1")
                       for _ in range(2)]
            _wait_for_queued(sqlite_db, 2)
        blocker.result(10)
        (first, created_first), (second, created_second) = (f.result(10) for f in futures)
    assert first.id == second.id and sorted([created_first, created_second]) == [False, True]
    assert _count(sqlite_db, Job) == 1


def test_with_more_queued_than_one_batch_takes_every_caller_gets_its_own_work_done(sqlite_db, monkeypatch):
    from rltrain_service.db import combine

    monkeypatch.setattr(combine, "MAX_BATCH", 2)
    _, spec = _spec()
    jobs = [new_job_row(spec, owner="alice") for _ in range(7)]
    with ThreadPoolExecutor(7) as pool:
        with sqlite_db.write():
            first = pool.submit(sqlite_db.write_combined, _insert(jobs[0]))
            while sqlite_db.combiner.batches == 0:
                time.sleep(0.005)
            rest = [pool.submit(sqlite_db.write_combined, _insert(job)) for job in jobs[1:]]
            _wait_for_queued(sqlite_db, 6)
        results = [first.result(10), *(f.result(10) for f in rest)]
    assert results == [job.id for job in jobs]  # each caller its own job, none reported done unwritten
    assert sqlite_db.combiner.batches == 4  # the first alone, then 6 in batches of at most 2
    assert _count(sqlite_db, Job) == 7
