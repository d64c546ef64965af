"""Latency paths: a queued job wakes an idle worker at once, a worker's commit wakes the API's event feed,
and one shared poller feeds every socket."""

from __future__ import annotations

import asyncio
import multiprocessing as mp
import socket
import threading
import time

import pytest
from sqlalchemy import select

from rltrain_service.api.event_feed import EncodedEvent, EventFeed
from rltrain_service.db.engine import Database
from rltrain_service.db.models import Event, Job
from rltrain_service.event_signal import LocalSender, PostgresListener, encode_line, listener_for, parse_line
from rltrain_service.jobs.events import NewEvent, append_events
from rltrain_service.jobs.store import get_job
from rltrain_service.worker.runner import Worker

from .factories import add_job, gridworld_spec, wait_until_succeeded


def test_an_idle_worker_claims_a_job_when_woken_not_at_its_next_poll(settings, db):
    slow_poll = settings.model_copy(update={"poll_interval": 60.0, "warm_up": False})
    wakeup = threading.Event()
    shutdown = threading.Event()
    worker = Worker(slow_poll, shutdown, wakeup=wakeup)
    thread = threading.Thread(target=worker.run, daemon=True)
    thread.start()
    try:
        time.sleep(0.3)  # the worker has polled the empty queue and sleeps for up to a minute
        job = add_job(db, total_episodes=5)
        wakeup.set()
        wait_until_succeeded(db, job.id, 10, "the woken worker did not run the job")
    finally:
        shutdown.set()
        wakeup.set()
        thread.join(10)
    assert not thread.is_alive()


def test_the_feed_wakes_every_waiter_of_a_job_with_one_query_per_tick(settings, db):
    job = add_job(db)
    start_seq = get_job(db, job.id).last_seq
    feed = EventFeed(db, interval=0.02)
    queries = []
    read = feed._read_last_seqs
    feed._read_last_seqs = lambda ids: queries.append(list(ids)) or read(ids)

    async def scenario():
        closed = asyncio.Event()
        waiters = [asyncio.create_task(feed.wait_past(job.id, start_seq, closed)) for _ in range(25)]
        await asyncio.sleep(0.2)
        assert not any(w.done() for w in waiters)  # nothing new yet
        with db.write() as session:
            append_events(session, job.id, [NewEvent("log", {"level": "info", "message": "hello"})])
        await asyncio.wait_for(asyncio.gather(*waiters), timeout=2)
        # A closed socket stops waiting even with no new events.
        gone = asyncio.Event()
        lonely = asyncio.create_task(feed.wait_past(job.id, start_seq + 1, gone))
        await asyncio.sleep(0.05)
        gone.set()
        await asyncio.wait_for(lonely, timeout=1)
        await feed.close()

    asyncio.run(scenario())
    ticks = len(queries)
    assert ticks >= 5
    assert all(ids == [job.id] for ids in queries)  # one query per tick, however many sockets wait
    assert not feed._waiters  # every waiter unregistered itself


def test_feed_survives_a_database_error_and_tries_again(settings, db):
    job = add_job(db)
    seen = get_job(db, job.id).last_seq - 1
    feed = EventFeed(db, interval=0.02)
    calls = []
    read = feed._read_last_seqs

    def flaky(ids):
        calls.append(1)
        if len(calls) <= 2:
            raise RuntimeError("database is locked")
        return read(ids)

    feed._read_last_seqs = flaky

    async def scenario():
        await asyncio.wait_for(feed.wait_past(job.id, seen, asyncio.Event()), timeout=2)
        await feed.close()

    asyncio.run(scenario())
    assert len(calls) >= 3


def test_sockets_at_the_same_position_share_one_read_and_a_failed_read_is_not_shared(db):
    feed = EventFeed(db, interval=0.02)
    reads = []

    async def fetch():
        reads.append(1)
        await asyncio.sleep(0.01)
        if len(reads) == 2:
            raise RuntimeError("database is locked")
        return [EncodedEvent(len(reads), False, "{}")]

    async def scenario():
        feed.join("job")
        feed.join("job")
        pages = await asyncio.gather(*(feed.page("job", 7, fetch) for _ in range(10)))
        assert len(reads) == 1 and all(p == pages[0] for p in pages)
        with pytest.raises(RuntimeError):
            await feed.page("job", 9, fetch)
        assert (await feed.page("job", 9, fetch))[0].seq == 3  # read again, not the cached failure
        feed.leave("job")
        assert "job" in feed._pages  # one socket still follows the job
        feed.leave("job")
        assert not feed._pages  # the last one took the job's cached pages with it

    asyncio.run(scenario())


def test_an_empty_page_is_not_served_again_once_the_job_moves_on(db):
    feed = EventFeed(db, interval=0.02)
    stored: list[EncodedEvent] = []
    reads = []

    async def fetch():
        reads.append(1)
        return list(stored)

    async def scenario():
        feed.join("job")
        assert await feed.page("job", 4, fetch) == []  # a socket at the tail: nothing new yet
        stored.append(EncodedEvent(5, False, "{}"))
        assert [e.seq for e in await feed.page("job", 4, fetch)] == [5]  # read again, not the empty answer
        assert [e.seq for e in await feed.page("job", 4, fetch)] == [5]  # a non-empty page is shared
        feed.leave("job")

    asyncio.run(scenario())
    assert len(reads) == 2


def test_a_database_reports_the_last_seqs_of_each_committed_write_with_events_and_nothing_else(settings):
    commits = []
    db = Database(settings.resolved_database_url(), on_commit=lambda seqs: commits.append(dict(seqs)))
    try:
        job = add_job(db)
        other = add_job(db)
        assert commits == [{job.id: 1}, {other.id: 1}]  # each job's "queued" status event
        with db.write() as session:
            append_events(session, job.id, [NewEvent("log", {"level": "info", "message": "a"})] * 3)
            append_events(session, other.id, [NewEvent("log", {"level": "info", "message": "b"})])
            append_events(session, job.id, [NewEvent("log", {"level": "info", "message": "c"})])
        assert commits[-1] == {job.id: 5, other.id: 2}
        with pytest.raises(RuntimeError), db.write() as session:
            append_events(session, job.id, [NewEvent("log", {"level": "info", "message": "never stored"})])
            raise RuntimeError("rolled back")
        with db.write() as session:  # a write without events (a heartbeat, say) says nothing
            session.get(Job, job.pk).heartbeat_at = None
        with db.read() as session:
            session.execute(select(Event)).all()
        assert len(commits) == 3
    finally:
        db.dispose()


def test_signal_lines_round_trip_and_garbage_is_skipped():
    assert parse_line(encode_line("job_0123", 10**12)) == ("job_0123", 10**12)
    assert [parse_line(x) for x in ("garbage", " 5", "job_a x", "")] == [None] * 4


def _commit_in_another_process(url, job_id) -> None:
    """A separate writer (a worker of another `serve`, or on another machine): its own Database only."""
    db = Database(url)
    try:
        with db.write() as session:
            append_events(session, job_id, [NewEvent("log", {"level": "info", "message": "from afar"})])
    finally:
        db.dispose()


def test_a_commit_in_another_process_wakes_the_feed_before_its_next_poll(db):
    """On SQLite through the socket beside the database file, on PostgreSQL through NOTIFY: the writer
    shares nothing with the API but the database."""
    job = add_job(db)
    seen = get_job(db, job.id).last_seq
    feed = EventFeed(db, interval=60.0)  # polling alone would take a minute
    reads = []
    read = feed._read_last_seqs
    feed._read_last_seqs = lambda ids: reads.append(1) or read(ids)

    async def scenario():
        listener = listener_for(db.url, feed.advance)
        await listener.start()
        if isinstance(listener, PostgresListener):
            await asyncio.wait_for(listener.listening.wait(), 10)
        waiter = asyncio.create_task(feed.wait_past(job.id, seen, asyncio.Event()))
        await asyncio.sleep(0.2)  # the poller has read once and waits for its next tick
        assert not waiter.done() and len(reads) == 1
        writer = mp.get_context("spawn").Process(target=_commit_in_another_process, args=(db.url, job.id))
        writer.start()
        await asyncio.wait_for(waiter, timeout=30)
        writer.join(10)
        assert len(reads) == 1  # the signal itself woke the socket: no read of the database
        feed.advance("job_nobody_follows", 5)  # ignored
        assert "job_nobody_follows" not in feed._latest
        await listener.stop()
        await feed.close()

    asyncio.run(scenario())


def test_one_commit_that_appends_to_several_jobs_signals_each_of_them_once(db):
    """A group's submission (or a packed worker's flush) appends to N jobs in one transaction: the commit
    tells the API about every one of them, each with its last seq, and a rolled-back one about none."""
    jobs = [add_job(db) for _ in range(3)]
    heard: list[tuple[str, int]] = []

    async def scenario():
        listener = listener_for(db.url, lambda job_id, seq: heard.append((job_id, seq)))
        if listener is None:  # SQLite without its local socket: nothing to listen on
            return
        await listener.start()
        if isinstance(listener, PostgresListener):
            await asyncio.wait_for(listener.listening.wait(), 10)
        with pytest.raises(RuntimeError), db.write() as session:
            append_events(session, jobs[0].id, [NewEvent("log", {"level": "info", "message": "undone"})])
            raise RuntimeError("rolled back")
        expected = []
        with db.write() as session:
            for job in jobs:
                append_events(session, job.id, [NewEvent("log", {"level": "info", "message": "one"})])
                expected.append((job.id, append_events(session, job.id, [
                    NewEvent("log", {"level": "info", "message": "two"})])))
        deadline = time.monotonic() + 10
        while sorted(heard) != sorted(expected) and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        await asyncio.sleep(0.2)  # nothing more comes
        await listener.stop()
        assert sorted(heard) == sorted(expected)

    asyncio.run(scenario())


def test_a_forged_or_stale_hint_does_not_make_a_socket_spin(db):
    """A hint past the job's real end (a forged datagram, say) wakes the socket once; it reads nothing,
    forgets the hint, and waits for real news."""
    job = add_job(db)
    seen = get_job(db, job.id).last_seq
    feed = EventFeed(db, interval=60.0)

    async def scenario():
        feed.join(job.id)
        feed.advance(job.id, seen + 1000)
        hint = feed.hint(job.id)
        await asyncio.wait_for(feed.wait_past(job.id, seen, asyncio.Event()), 5)  # woken by the hint
        feed.found_nothing_after(job.id, seen, hint)  # the socket's page was empty
        waiter = asyncio.create_task(feed.wait_past(job.id, seen, asyncio.Event()))
        await asyncio.sleep(0.2)
        assert not waiter.done()  # waits, instead of waking again and again
        feed.advance(job.id, seen + 1)
        await asyncio.wait_for(waiter, 5)
        feed.found_nothing_after(job.id, seen, hint)  # an old read's hint: the new one stays
        assert feed.hint(job.id) == seen + 1
        feed.leave(job.id)
        await feed.close()

    asyncio.run(scenario())


def test_a_commit_signalled_while_a_socket_reads_its_page_is_not_lost(db):
    # The socket has joined and is reading its page when the worker's line arrives; only then does it
    # wait. The database never shows the new seq here, so only the remembered signal can wake it, and
    # the poller's next tick is a minute away (CI once waited out a 30 s poll in exactly this gap).
    job = add_job(db)
    seen = get_job(db, job.id).last_seq
    feed = EventFeed(db, interval=60.0)

    async def scenario():
        other = asyncio.create_task(feed.wait_past("job_keeps_the_poller_asleep", 0, asyncio.Event()))
        await asyncio.sleep(0.05)  # the poller has run its first read and sleeps
        feed.join(job.id)
        feed.advance(job.id, seen + 1)  # no socket of this job is waiting yet
        await asyncio.wait_for(feed.wait_past(job.id, seen, asyncio.Event()), timeout=5)
        feed.leave(job.id)
        assert job.id not in feed._latest  # forgotten with its last follower
        other.cancel()
        await feed.close()

    asyncio.run(scenario())


def test_a_writer_never_blocks_on_the_local_signal(tmp_path):
    folder = tmp_path / "rltrain.db.events"
    sender = LocalSender(folder)
    started = time.monotonic()
    for i in range(1000):  # no API has ever listened: nothing to send to, silently
        sender({"job_0123456789abcdef": i})
    folder.mkdir()
    listening = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    listening.bind(str(folder / "1-abc"))
    for i in range(100_000):  # a listener that never reads: the buffer fills, sends fail, none blocks
        sender({"job_0123456789abcdef": i})
    assert time.monotonic() - started < 10
    listening.close()  # gone without unlinking, as a killed API: its socket is cleared at the next send
    sender({"job_0123456789abcdef": 0})
    assert list(folder.iterdir()) == []
    sender.close()


def test_two_apis_on_one_sqlite_database_are_both_woken(tmp_path):
    """The local socket is SQLite's signal (PostgreSQL's NOTIFY reaches every listener by design)."""
    from rltrain_service.db.migrate import upgrade_to_head

    url = f"sqlite:///{tmp_path / 'rltrain.db'}"
    upgrade_to_head(url)
    db = Database(url)
    woken: list[list[tuple[str, int]]] = [[], []]

    async def scenario():
        listeners = [listener_for(db.url, lambda j, s, i=i: woken[i].append((j, s))) for i in range(2)]
        for listener in listeners:
            await listener.start()
        job = add_job(db)
        await asyncio.sleep(0.2)
        for listener in listeners:
            await listener.stop()
        return job.id

    job_id = asyncio.run(scenario())
    db.dispose()
    assert woken == [[(job_id, 1)], [(job_id, 1)]]


def test_the_apis_own_write_wakes_the_jobs_sockets_before_the_next_poll(settings, db):
    from fastapi.testclient import TestClient

    from rltrain_service.api.app import create_app
    from rltrain_service.auth import create_key

    key = create_key(db, "alice")[1]
    app = create_app(settings.model_copy(update={"events_poll_interval": 60.0}))  # a minute: only a wake-up helps
    with TestClient(app, headers={"Authorization": f"Bearer {key}"}) as api:
        job_id = api.post("/api/v1/jobs", json=gridworld_spec()).json()["id"]  # queued: no worker runs here
        with api.websocket_connect(f"/api/v1/jobs/{job_id}/events") as ws:
            first = ws.receive_json()
            assert first["type"] == "status" and first["data"]["status"] == "queued"
            time.sleep(0.2)  # the socket has sent what there was and waits
            started = time.monotonic()
            assert api.post(f"/api/v1/jobs/{job_id}/cancel").status_code == 202
            last = ws.receive_json()
            assert last["type"] == "status" and last["data"]["status"] == "cancelled"
            assert time.monotonic() - started < 10
