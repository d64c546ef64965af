"""The API's writes in the event loop (api/inline.py: ``write_in_loop``; db/engine.py: ``transaction``):
the same rows and events as the plain thread path, waits for a lock asleep in the loop, the lock timeout's
transient fault when it stays taken, and an error that rolls back everything the write did."""

from __future__ import annotations

import asyncio
import sqlite3
import threading
import time
from collections.abc import Iterator, Mapping

import pytest
from sqlalchemy import func, select
from sqlalchemy.engine import make_url
from sqlalchemy.exc import OperationalError

from rltrain_service.api.inline import write_in_loop
from rltrain_service.db.engine import Database, WriteWouldWait
from rltrain_service.db.faults import is_transient
from rltrain_service.db.migrate import upgrade_to_head
from rltrain_service.db.models import Event, Job
from rltrain_service.jobs import store
from rltrain_service.jobs.resolve import resolve_job
from rltrain_service.settings import Settings
from rltrain_service.spec import JobCreate
from tests.factories import gridworld_spec
from tests.loop_watch import with_ticker


def _request(tmp_path, **overrides):
    request = JobCreate.model_validate(gridworld_spec(**overrides))
    return request, resolve_job(request, Settings(data_dir=tmp_path))


def _stored(db: Database, job_id: str) -> tuple[dict, list[tuple[int, str, dict]]]:
    with db.read() as session:
        job = session.scalar(select(Job).where(Job.id == job_id))
        assert job is not None
        events = session.execute(select(Event.seq, Event.type, Event.data).where(Event.job_id == job_id)
                                 .order_by(Event.seq)).all()
        row = {column: getattr(job, column) for column in ("status", "owner", "agent", "env", "priority", "spec",
                                                            "idempotency_key", "last_seq")}
    return row, [(seq, kind, data) for seq, kind, data in events]


@pytest.fixture
def signalled_db(database_url) -> Iterator[tuple[Database, list[Mapping[str, int]]]]:
    signals: list[Mapping[str, int]] = []
    database = Database(database_url, on_commit=signals.append)
    yield database, signals
    database.dispose()


def test_a_write_in_the_loop_stores_what_the_thread_path_stores(tmp_path, signalled_db):
    """``store.create_job`` through ``write_in_loop`` and called plainly: the same job row, the same first
    event, and the same commit signal (on PostgreSQL the loop's write runs on its asynchronous connections)."""
    db, signals = signalled_db
    request, resolved = _request(tmp_path)
    inline, created = asyncio.run(write_in_loop(db, store.create_job, db, request, resolved, owner="erin",
                                                idempotency_key="k1", max_active=10))
    assert created
    plain, _ = store.create_job(db, request, resolved, owner="erin", idempotency_key="k2", max_active=10)
    (inline_row, inline_events), (plain_row, plain_events) = _stored(db, inline.id), _stored(db, plain.id)
    assert {**inline_row, "idempotency_key": None} == {**plain_row, "idempotency_key": None}
    assert inline_row["idempotency_key"] == "k1" and inline_row["status"] == "queued"
    assert inline_events == plain_events and inline_events[0][:2] == (1, "status")
    if db.is_sqlite:  # PostgreSQL tells the API by NOTIFY inside the transaction, not by on_commit
        assert signals == [{inline.id: 1}, {plain.id: 1}]


def test_a_failed_write_in_the_loop_leaves_nothing_and_the_next_one_lands(tmp_path, signalled_db):
    """An exception inside the write rolls back all of it (statements already run included), nothing is
    announced, and the connection it used is fine for the next write."""
    db, signals = signalled_db
    request, resolved = _request(tmp_path)

    def create_then_fail() -> None:
        store.create_job(db, request, resolved, owner="erin")
        raise ValueError("refused after writing")

    with pytest.raises(ValueError, match="refused after writing"):
        asyncio.run(write_in_loop(db, create_then_fail))
    with db.read() as session:
        assert session.scalar(select(func.count()).select_from(Job)) == 0
    assert signals == []
    job, _ = asyncio.run(write_in_loop(db, store.create_job, db, request, resolved, owner="erin"))
    assert _stored(db, job.id)[0]["status"] == "queued"


def test_a_refused_write_inside_keeps_the_others_of_the_same_transaction(tmp_path, signalled_db):
    """Each ``db.write()`` inside an inline write is its own savepoint: the active-job limit refusing the
    second submission (429) rolls back only that one, as it does on the plain path."""
    from rltrain_service.errors import RateLimited

    db, _ = signalled_db
    request, resolved = _request(tmp_path)

    def two_submissions() -> tuple[str, str]:
        first, _ = store.create_job(db, request, resolved, owner="erin", max_active=1)
        try:
            store.create_job(db, request, resolved, owner="erin", max_active=1)
        except RateLimited as refused:
            return first.id, type(refused).__name__
        return first.id, "accepted"

    first_id, second = asyncio.run(write_in_loop(db, two_submissions))
    assert second == "RateLimited"
    with db.read() as session:
        assert session.scalars(select(Job.id)).all() == [first_id]


def _sqlite_db(tmp_path, lock_timeout: float = 10.0) -> tuple[str, Database]:
    url = f"sqlite:///{tmp_path / 'rltrain.db'}"
    upgrade_to_head(url)
    return url, Database(url, lock_timeout=lock_timeout)


def _hold_write_lock(url: str) -> sqlite3.Connection:
    holder = sqlite3.connect(make_url(url).database, isolation_level=None, check_same_thread=False)
    holder.execute("BEGIN IMMEDIATE")
    return holder


def test_a_sqlite_write_waits_for_another_process_lock_asleep_in_the_loop(tmp_path):
    """Another connection holds SQLite's write lock for 0.5 s: the loop keeps running while the write
    waits, and the write lands once the lock is given back."""
    url, db = _sqlite_db(tmp_path)
    holder = _hold_write_lock(url)
    threading.Timer(0.5, holder.rollback).start()
    request, resolved = _request(tmp_path)
    try:
        (job, created), waited, gap = asyncio.run(with_ticker(
            write_in_loop(db, store.create_job, db, request, resolved, owner="erin")))
        assert created and waited >= 0.45, f"it did not wait for the lock ({waited:.3f} s)"
        assert gap < 0.2, f"the event loop stalled {gap:.3f} s"
        assert _stored(db, job.id)[0]["status"] == "queued"
    finally:
        holder.close()
        db.dispose()


def test_a_sqlite_write_waits_for_this_process_writer_turn_asleep_in_the_loop(tmp_path):
    """A thread of the same process is inside ``db.write()`` (it holds the writer turn) for 0.3 s."""
    _, db = _sqlite_db(tmp_path)
    request, resolved = _request(tmp_path)
    inside = threading.Event()

    def slow_writer() -> None:
        with db.write():
            inside.set()
            time.sleep(0.3)

    thread = threading.Thread(target=slow_writer)
    thread.start()
    inside.wait(5)
    try:
        (job, _), waited, gap = asyncio.run(with_ticker(
            write_in_loop(db, store.create_job, db, request, resolved, owner="erin")))
        assert waited >= 0.2 and gap < 0.2
        assert _stored(db, job.id)[0]["status"] == "queued"
    finally:
        thread.join(5)
        db.dispose()


def test_a_sqlite_lock_held_past_the_lock_timeout_is_the_transient_fault(tmp_path):
    """The lock stays taken: after the database's lock timeout the write fails as a plain write does
    ("database is locked", transient: the API answers 503), having written nothing."""
    url, db = _sqlite_db(tmp_path, lock_timeout=0.3)
    holder = _hold_write_lock(url)
    request, resolved = _request(tmp_path)
    try:
        with pytest.raises(OperationalError, match="database is locked") as failed:
            asyncio.run(write_in_loop(db, store.create_job, db, request, resolved, owner="erin"))
        assert is_transient(failed.value)
        holder.rollback()
        with db.read() as session:
            assert session.scalar(select(func.count()).select_from(Job)) == 0
    finally:
        holder.close()
        db.dispose()


def test_a_transaction_that_must_not_wait_never_waits(tmp_path):
    """``transaction(wait=False)`` itself: WriteWouldWait at once while another connection holds the lock."""
    url, db = _sqlite_db(tmp_path)
    holder = _hold_write_lock(url)
    try:
        started = time.perf_counter()
        for _ in range(20):  # and again: a refused try leaves no connection stuck in a transaction
            with pytest.raises(WriteWouldWait), db.transaction(wait=False):
                pass
        assert time.perf_counter() - started < 1.0
        holder.rollback()
        with db.transaction(wait=False):
            job, _ = store.create_job(db, *_request(tmp_path), owner="erin")
        assert _stored(db, job.id)[0]["status"] == "queued"
    finally:
        holder.close()
        db.dispose()


def _signalled_sqlite_db(tmp_path, lock_timeout: float = 10.0) -> tuple[str, Database, list[Mapping[str, int]]]:
    url = f"sqlite:///{tmp_path / 'rltrain.db'}"
    upgrade_to_head(url)
    signals: list[Mapping[str, int]] = []
    return url, Database(url, lock_timeout=lock_timeout, on_commit=signals.append), signals


async def _until_waiting(tasks: list[asyncio.Task], rounds: int = 20) -> None:
    """Let ``tasks`` start (each finds the lock taken and waits)."""
    for _ in range(rounds):
        await asyncio.sleep(0.005)
    assert not any(task.done() for task in tasks), "a write did not wait for the lock"


def test_a_sqlite_write_that_came_later_does_not_overtake_one_that_waits(tmp_path):
    """A write waits for the lock; the lock is given back and, before the waiting write's next try, a new
    write arrives with the lock free: it queues behind the waiting one instead of taking the lock first (under
    load a waiting POST was overtaken again and again and waited 180 ms: docs/benchmarks.md)."""
    url, db, signals = _signalled_sqlite_db(tmp_path)
    holder = _hold_write_lock(url)
    request, resolved = _request(tmp_path)

    async def scenario() -> tuple[str, str]:
        waiting = asyncio.create_task(write_in_loop(db, store.create_job, db, request, resolved, owner="erin"))
        await _until_waiting([waiting])
        holder.rollback()
        later, _ = await write_in_loop(db, store.create_job, db, request, resolved, owner="erin")
        first, _ = await waiting
        return first.id, later.id

    try:
        first_id, later_id = asyncio.run(scenario())
        with db.read() as session:
            assert session.scalars(select(Job.id).order_by(Job.pk)).all() == [first_id, later_id]
        assert [list(signal) for signal in signals] == [[first_id, later_id]]  # one shared commit
    finally:
        holder.close()
        db.dispose()


def test_sqlite_writes_that_waited_together_share_one_transaction_in_their_order(tmp_path):
    """Eight writes wait for the lock at once: when it frees, they commit in one transaction (one commit
    signal), stored in the order they came, each with its result."""
    url, db, signals = _signalled_sqlite_db(tmp_path)
    holder = _hold_write_lock(url)
    request, resolved = _request(tmp_path)

    async def scenario() -> list[str]:
        tasks = []
        for n in range(8):
            tasks.append(asyncio.create_task(
                write_in_loop(db, store.create_job, db, request, resolved, owner=f"user{n}")))
            await asyncio.sleep(0.002)
        await _until_waiting(tasks)
        holder.rollback()
        return [job.id for job, created in await asyncio.gather(*tasks) if created]

    try:
        (ids, _, gap) = asyncio.run(with_ticker(scenario()))
        assert len(ids) == 8 and gap < 0.2
        with db.read() as session:
            stored = session.execute(select(Job.id, Job.owner).order_by(Job.pk)).all()
        assert [tuple(row) for row in stored] == [(job_id, f"user{n}") for n, job_id in enumerate(ids)]
        assert [sorted(signal) for signal in signals] == [sorted(ids)]
        for job_id in ids:
            assert _stored(db, job_id)[1][0][:2] == (1, "status")
    finally:
        holder.close()
        db.dispose()


def test_more_waiting_writes_than_one_transaction_takes_go_in_the_next(tmp_path):
    """MAX_SHARED + 4 writes wait: the first MAX_SHARED commit together, the other four in the next
    transaction, all in their order."""
    from rltrain_service.api.inline import MAX_SHARED

    url, db, signals = _signalled_sqlite_db(tmp_path)
    holder = _hold_write_lock(url)
    request, resolved = _request(tmp_path)

    async def scenario() -> list[str]:
        tasks = [asyncio.create_task(write_in_loop(db, store.create_job, db, request, resolved, owner="erin"))
                 for _ in range(MAX_SHARED + 4)]
        await _until_waiting(tasks)
        holder.rollback()
        return [job.id for job, _ in await asyncio.gather(*tasks)]

    try:
        ids = asyncio.run(scenario())
        assert [sorted(signal) for signal in signals] == [sorted(ids[:MAX_SHARED]), sorted(ids[MAX_SHARED:])]
        with db.read() as session:
            assert session.scalars(select(Job.id).order_by(Job.pk)).all() == ids
    finally:
        holder.close()
        db.dispose()


def test_a_refused_write_in_a_shared_transaction_leaves_the_others(tmp_path):
    """Five submissions of one user wait together under an active-job limit of 3: the first three land,
    the last two get the 429 they would get alone, and a write that raises leaves none of its rows and
    no commit signal for itself."""
    from rltrain_service.errors import RateLimited

    url, db, signals = _signalled_sqlite_db(tmp_path)
    holder = _hold_write_lock(url)
    request, resolved = _request(tmp_path)

    def create_then_fail() -> None:
        store.create_job(db, request, resolved, owner="frank")
        raise ValueError("refused after writing")

    async def scenario() -> list:
        tasks = [asyncio.create_task(write_in_loop(db, store.create_job, db, request, resolved, owner="erin",
                                                   max_active=3)) for _ in range(5)]
        tasks.insert(2, asyncio.create_task(write_in_loop(db, create_then_fail)))
        await _until_waiting(tasks)
        holder.rollback()
        return await asyncio.gather(*tasks, return_exceptions=True)

    try:
        outcomes = asyncio.run(scenario())
        assert isinstance(outcomes[2], ValueError)
        landed = [o[0].id for o in outcomes if isinstance(o, tuple)]
        assert len(landed) == 3 and [type(o) for o in outcomes[4:]] == [RateLimited, RateLimited]
        with db.read() as session:
            assert session.execute(select(Job.id, Job.owner).order_by(Job.pk)).all() == \
                [(job_id, "erin") for job_id in landed]
        assert sorted(job_id for signal in signals for job_id in signal) == sorted(landed)
    finally:
        holder.close()
        db.dispose()


def test_two_waiting_writes_with_one_idempotency_key_create_one_job(tmp_path):
    """Two retries of one submission (one Idempotency-Key) wait together: one job, and the second gets
    it back (created False), as when they run one after the other; in a shared transaction the second's
    lookup of the winner, on another connection, could not see it, so it runs again after the commit."""
    url, db, _ = _signalled_sqlite_db(tmp_path)
    holder = _hold_write_lock(url)
    request, resolved = _request(tmp_path)

    async def scenario() -> list:
        tasks = [asyncio.create_task(write_in_loop(db, store.create_job, db, request, resolved, owner="erin",
                                                   idempotency_key="retry-1")) for _ in range(2)]
        await _until_waiting(tasks)
        holder.rollback()
        return await asyncio.gather(*tasks)

    try:
        (first, first_created), (second, second_created) = asyncio.run(scenario())
        assert first_created and not second_created and first.id == second.id
        with db.read() as session:
            assert session.scalars(select(Job.id)).all() == [first.id]
    finally:
        holder.close()
        db.dispose()


def test_waiting_writes_give_up_after_the_lock_timeout_and_a_gone_caller_writes_nothing(tmp_path):
    """Three writes wait; one caller goes away (its task cancelled); the lock stays taken past the lock
    timeout: the other two fail with the transient fault, nothing is written, and the next write, with
    the lock free, lands at once."""
    url, db, _ = _signalled_sqlite_db(tmp_path, lock_timeout=0.3)
    holder = _hold_write_lock(url)
    request, resolved = _request(tmp_path)

    async def scenario() -> list:
        tasks = [asyncio.create_task(write_in_loop(db, store.create_job, db, request, resolved, owner="erin"))
                 for _ in range(3)]
        await _until_waiting(tasks)
        tasks[1].cancel()
        return await asyncio.gather(*tasks, return_exceptions=True)

    try:
        outcomes = asyncio.run(scenario())
        assert isinstance(outcomes[1], asyncio.CancelledError)
        for failed in (outcomes[0], outcomes[2]):
            assert isinstance(failed, OperationalError) and is_transient(failed)
        holder.rollback()
        with db.read() as session:
            assert session.scalar(select(func.count()).select_from(Job)) == 0
        job, _ = asyncio.run(write_in_loop(db, store.create_job, db, request, resolved, owner="erin"))
        assert _stored(db, job.id)[0]["status"] == "queued"
    finally:
        holder.close()
        db.dispose()


class _Abort(BaseException):
    """Not an Exception: what a write should never raise, and the queue must survive."""


def test_a_write_that_raises_past_exception_leaves_no_caller_waiting(tmp_path):
    """A queued write raises what is not an Exception: the task that ran the shared transaction ends, and
    every caller in it, and behind it, gets an answer (cancelled) instead of waiting for ever; nothing of
    that transaction is stored, and the next write lands."""
    url, db, _ = _signalled_sqlite_db(tmp_path)
    holder = _hold_write_lock(url)
    request, resolved = _request(tmp_path)

    def aborted() -> None:
        store.create_job(db, request, resolved, owner="frank")
        raise _Abort

    async def scenario() -> tuple[list[bool], str]:
        tasks = [asyncio.create_task(write_in_loop(db, store.create_job, db, request, resolved, owner="erin")),
                 asyncio.create_task(write_in_loop(db, aborted)),
                 asyncio.create_task(write_in_loop(db, store.create_job, db, request, resolved, owner="erin"))]
        await _until_waiting(tasks)
        holder.rollback()
        done, _ = await asyncio.wait(tasks, timeout=5)
        assert len(done) == 3, "a caller was left waiting"
        job, _ = await write_in_loop(db, store.create_job, db, request, resolved, owner="erin")
        return [task.cancelled() for task in tasks], job.id

    try:
        cancelled, later = asyncio.run(scenario())
        assert cancelled == [True, True, True]
        with db.read() as session:
            assert session.scalars(select(Job.id)).all() == [later]
    finally:
        holder.close()
        db.dispose()


def test_a_refused_commit_of_a_shared_transaction_fails_every_write_in_it(tmp_path):
    """Three writes wait together and their one commit is refused (a full disk): each caller gets that
    error, none of their rows is stored, and with the fault gone the next write lands."""
    url, db, signals = _signalled_sqlite_db(tmp_path)
    holder = _hold_write_lock(url)
    request, resolved = _request(tmp_path)
    originals = [(engine.dialect, engine.dialect.do_commit) for engine in db.engines]

    def refused(_dbapi_connection) -> None:
        raise sqlite3.OperationalError("database or disk is full")

    async def scenario() -> list:
        tasks = [asyncio.create_task(write_in_loop(db, store.create_job, db, request, resolved, owner="erin"))
                 for _ in range(3)]
        await _until_waiting(tasks)
        for dialect, _ in originals:
            dialect.do_commit = refused  # type: ignore[method-assign]
        holder.rollback()
        return await asyncio.gather(*tasks, return_exceptions=True)

    try:
        outcomes = asyncio.run(scenario())
        for dialect, original in originals:
            dialect.do_commit = original  # type: ignore[method-assign]
        assert all(isinstance(o, OperationalError) and "disk is full" in str(o) for o in outcomes), outcomes
        with db.read() as session:
            assert session.scalar(select(func.count()).select_from(Job)) == 0
        assert signals == []
        job, _ = asyncio.run(write_in_loop(db, store.create_job, db, request, resolved, owner="erin"))
        assert _stored(db, job.id)[0]["status"] == "queued"
    finally:
        for dialect, original in originals:
            dialect.do_commit = original  # type: ignore[method-assign]
        holder.close()
        db.dispose()


@pytest.mark.postgres
def test_postgres_writes_in_the_loop_interleave_each_in_its_own_transaction(tmp_path, postgres_db):
    """On PostgreSQL the loop's writes run on asynchronous connections, in the loop's own thread, and
    while one waits for the server the others go on: 24 submissions at once, each pausing inside its
    transaction, every third failing after its insert. Each is its own transaction (the state that
    makes it one is per task, not per thread): the 16 that succeed are stored with their first event,
    the 8 that fail leave nothing, and the loop never stalls."""
    from sqlalchemy import text

    db = postgres_db
    request, resolved = _request(tmp_path)
    loop_thread = threading.get_ident()
    threads: set[int] = set()

    def submit(n: int) -> str:
        threads.add(threading.get_ident())
        job, _ = store.create_job(db, request, resolved, owner=f"user{n}")
        with db.write() as session:  # a savepoint of the same transaction: it waits for the server
            session.execute(text("SELECT pg_sleep(0.05)"))
        if n % 3 == 0:
            raise ValueError(f"submission {n} refused after writing")
        return job.id

    async def all_at_once() -> list[str | BaseException]:
        return await asyncio.gather(*(write_in_loop(db, submit, n) for n in range(24)), return_exceptions=True)

    outcomes, took, gap = asyncio.run(with_ticker(all_at_once()))
    stored = [o for o in outcomes if isinstance(o, str)]
    assert len(stored) == 16 and sum(isinstance(o, ValueError) for o in outcomes) == 8
    assert threads == {loop_thread}, "a write ran in a thread"
    assert took < 24 * 0.05, f"the writes did not overlap ({took:.2f} s)"
    assert gap < 0.2, f"the event loop stalled {gap:.3f} s"
    with db.read() as session:
        assert sorted(session.scalars(select(Job.id)).all()) == sorted(stored)
        assert session.scalar(select(func.count()).select_from(Event)) == 16
    for job_id in stored:
        assert _stored(db, job_id)[1][0][:2] == (1, "status")


@pytest.mark.postgres
def test_postgres_loop_connections_follow_a_new_event_loop(tmp_path, postgres_db):
    """Asynchronous connections belong to the loop that opened them: the same Database used from a
    second ``asyncio.run`` (a new loop) opens fresh ones and works."""
    db = postgres_db
    request, resolved = _request(tmp_path)
    first, _ = asyncio.run(write_in_loop(db, store.create_job, db, request, resolved, owner="erin"))
    second, _ = asyncio.run(write_in_loop(db, store.create_job, db, request, resolved, owner="erin"))
    assert _stored(db, first.id)[0]["status"] == _stored(db, second.id)[0]["status"] == "queued"
