"""Storage and queue on both SQLite and PostgreSQL: schema by Alembic, atomic claims, event sequence numbers."""

from __future__ import annotations

import hashlib
import multiprocessing as mp
import time

import pytest
from sqlalchemy import inspect, select, text

from rltrain_service.db.engine import Database
from rltrain_service.db.models import Event, Job
from rltrain_service.jobs.checkpoint_store import checkpoint_store
from rltrain_service.jobs.events import NewEvent, append_events
from rltrain_service.jobs.queue import (
    Claim,
    LeaseLost,
    ProgressUpdate,
    claim_next_job,
    finish_job,
    heartbeat,
    record_progress,
)
from rltrain_service.jobs.status import IllegalTransition, JobStatus, check_transition

from .factories import add_job


def test_schema_comes_from_alembic_at_head(db):
    tables = set(inspect(db.engine).get_table_names())
    assert {"jobs", "events", "metric_chunks", "checkpoints", "api_keys", "executors", "submissions",
            "alembic_version"} <= tables
    with db.read() as session:
        assert session.execute(text("select version_num from alembic_version")).scalar_one() == "0012"
    indexes = {index["name"] for index in inspect(db.engine).get_indexes("events")}
    assert {"ix_events_job_type_seq", "ix_events_job_type_kind_seq"} <= indexes


def test_sqlite_runs_with_wal_busy_timeout_and_foreign_keys(tmp_path):
    db = Database(f"sqlite:///{tmp_path / 'pragmas.db'}")
    with db.engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() >= 10_000
    db.dispose()


def test_claim_order_is_priority_then_first_come(db):
    low = add_job(db, priority=0)
    high = add_job(db, priority=5)
    low2 = add_job(db, priority=0)
    order = [claim_next_job(db, "w", 30).job_id for _ in range(3)]
    assert order == [high.id, low.id, low2.id]
    assert claim_next_job(db, "w", 30) is None


def _claim_until_empty(url: str, worker: str, out) -> None:
    db = Database(url)
    claimed = []
    while (claim := claim_next_job(db, worker, 30)) is not None:
        claimed.append(claim.job_id)
    db.dispose()
    out.put(claimed)


def test_concurrent_claimers_never_share_a_job(db, database_url):
    ids = {add_job(db).id for _ in range(40)}
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    procs = [ctx.Process(target=_claim_until_empty, args=(database_url, f"w{i}", out)) for i in range(4)]
    for p in procs:
        p.start()
    results = [out.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(30)
        assert p.exitcode == 0
    claimed = [job_id for r in results for job_id in r]
    assert sorted(claimed) == sorted(ids)  # every job once, none twice
    with db.read() as session:
        assert {j.status for j in session.scalars(select(Job))} == {"running"}
        assert {j.attempts for j in session.scalars(select(Job))} == {1}


def _append_many(url: str, job_id: str, batches: int) -> None:
    db = Database(url)
    for i in range(batches):
        with db.write() as session:
            append_events(session, job_id, [NewEvent("log", {"i": i, "j": k}) for k in range(5)])
    db.dispose()


def test_concurrent_writers_get_contiguous_unique_seqs(db, database_url):
    job = add_job(db)
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_append_many, args=(database_url, job.id, 30)) for _ in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
        assert p.exitcode == 0  # a "database is locked" would have crashed the writer
    with db.read() as session:
        seqs = list(session.scalars(select(Event.seq).where(Event.job_id == job.id).order_by(Event.seq)))
    assert seqs == list(range(1, 1 + 1 + 3 * 30 * 5))  # the queued status event, then every batch


def test_writes_from_a_stale_lease_are_refused(db):
    job = add_job(db)
    claim = claim_next_job(db, "w", 30)
    stale = Claim(job.id, "not-the-token", claim.attempt)
    with pytest.raises(LeaseLost):
        heartbeat(db, stale, 30)
    with pytest.raises(LeaseLost):
        record_progress(db, checkpoint_store(db), stale, ProgressUpdate([], 1, 1))
    with pytest.raises(LeaseLost):
        finish_job(db, checkpoint_store(db), stale, JobStatus.SUCCEEDED)
    finish_job(db, checkpoint_store(db), claim, JobStatus.SUCCEEDED)
    with pytest.raises(LeaseLost):  # once finished, even the real holder cannot write
        heartbeat(db, claim, 30)


def test_state_machine_refuses_illegal_moves():
    check_transition("queued", JobStatus.RUNNING)
    check_transition("running", JobStatus.QUEUED)
    for terminal in ("succeeded", "failed", "cancelled"):
        with pytest.raises(IllegalTransition):
            check_transition(terminal, JobStatus.RUNNING)
    with pytest.raises(IllegalTransition):
        check_transition("queued", JobStatus.SUCCEEDED)


def test_progress_batches_land_with_the_job_progress(db):
    job = add_job(db)
    claim = claim_next_job(db, "w", 30)
    events = [NewEvent("metric", {"values": {"return": float(i)}}, kind="episode", timestep=i, episode=i)
              for i in range(1, 201)]
    record_progress(db, checkpoint_store(db), claim,
                    ProgressUpdate(events, 200, 200, 1234.0, {"mean_return_last_100": 150.5}))
    with db.read() as session:
        row = session.scalar(select(Job).where(Job.id == job.id))
        count = len(list(session.scalars(select(Event).where(Event.job_id == job.id, Event.type == "metric"))))
    assert (row.progress_timesteps, row.steps_per_second, row.mean_return_last_100) == (200, 1234.0, 150.5)
    assert count == 200


def test_expired_lease_is_requeued_then_fails_worker_lost_after_max_attempts(db):
    import time

    from rltrain_service.jobs.queue import requeue_expired_leases

    job = add_job(db)
    first = claim_next_job(db, "w1", lease_seconds=0.2)
    assert requeue_expired_leases(db, max_attempts=2) == []  # still leased
    time.sleep(0.3)
    assert requeue_expired_leases(db, max_attempts=2) == [job.id]
    second = claim_next_job(db, "w2", lease_seconds=0.2)
    assert (second.job_id, second.attempt) == (job.id, 2)
    with pytest.raises(LeaseLost):  # the first worker, waking up, is fenced off
        record_progress(db, checkpoint_store(db), first, ProgressUpdate([], 10, 1))
    time.sleep(0.3)
    assert requeue_expired_leases(db, max_attempts=2) == [job.id]
    with db.read() as session:
        row = session.scalar(select(Job).where(Job.id == job.id))
        statuses = [e.data["status"] for e in session.scalars(
            select(Event).where(Event.job_id == job.id, Event.type == "status").order_by(Event.seq))]
    assert (row.status, row.error_code, row.attempts) == ("failed", "worker_lost", 2)
    assert statuses == ["queued", "running", "queued", "running", "failed"]
    assert claim_next_job(db, "w3", 30) is None


def test_a_best_checkpoint_waits_for_the_flush_and_lands_in_order_with_the_metrics(db):
    import threading

    import numpy as np

    from rltrain_service.db.models import Checkpoint
    from rltrain_service.worker.hooks import JobHooks

    job = add_job(db)
    claim = claim_next_job(db, "w", 30)
    hooks = JobHooks(db, checkpoint_store(db), claim, flush_interval=60.0, keep_last=3, stop=threading.Event())
    tensors = {"w": np.arange(4, dtype=np.float32)}
    for i in range(150):
        hooks.metric("episode", i, i, {"return": float(i)})
    hooks.checkpoint("best", 150, 150, 10.0, tensors, {"kind": "best"})
    hooks.checkpoint("best", 150, 150, 12.0, tensors, {"kind": "best"})  # supersedes the first, unwritten
    hooks.metric("episode", 151, 151, {"return": 151.0})
    with db.read() as session:
        assert session.scalars(select(Checkpoint).where(Checkpoint.job_id == job.id)).all() == []  # not yet
    hooks.flush()
    with db.read() as session:
        stored = session.scalars(select(Checkpoint).where(Checkpoint.job_id == job.id)).all()
        log = session.scalars(select(Event).where(Event.job_id == job.id).order_by(Event.seq)).all()
        row = session.scalar(select(Job).where(Job.id == job.id))
    assert [(c.kind, c.eval_return) for c in stored] == [("best", 12.0)]
    after_claim = [e for e in log if e.type != "status"]
    assert [e.type for e in after_claim] == ["metric"] * 150 + ["checkpoint", "metric"]
    assert after_claim[150].data["id"] == stored[0].id
    assert row.mean_return_last_100 == pytest.approx(np.mean([*range(51, 150), 151]))  # the last 100 returns


def test_finishing_a_job_writes_its_last_progress_and_best_checkpoint_before_the_status_event(db):
    import threading

    import numpy as np

    from rltrain_service.db.models import Checkpoint
    from rltrain_service.worker.hooks import JobHooks

    job = add_job(db)
    claim = claim_next_job(db, "w", 30)
    commits = []
    db.on_commit = lambda seqs: commits.append(dict(seqs))
    hooks = JobHooks(db, checkpoint_store(db), claim, flush_interval=60.0, keep_last=3, stop=threading.Event())
    for i in range(1, 31):
        hooks.metric("episode", i, i, {"return": float(i)})
    hooks.checkpoint("best", 30, 30, 20.0, {"w": np.zeros(2, dtype=np.float32)}, {"kind": "best"})
    hooks.metric("episode", 31, 31, {"return": 31.0})
    hooks.timesteps, hooks.episodes = 31, 31
    finish_job(db, checkpoint_store(db), claim, JobStatus.SUCCEEDED, progress=hooks.take_progress())
    assert len(commits) == 1  # one transaction: metrics, checkpoint and the end
    with db.read() as session:
        log = session.scalars(select(Event).where(Event.job_id == job.id).order_by(Event.seq)).all()
        row = session.scalar(select(Job).where(Job.id == job.id))
        stored = session.scalars(select(Checkpoint).where(Checkpoint.job_id == job.id)).all()
    assert [e.type for e in log[2:]] == ["metric"] * 30 + ["checkpoint", "metric", "status"]
    assert log[-1].data["status"] == "succeeded"
    assert (row.status, row.progress_timesteps, row.progress_episodes) == ("succeeded", 31, 31)
    assert row.mean_return_last_100 == pytest.approx(np.mean(range(1, 32)))
    assert [c.kind for c in stored] == ["best"]


def test_migration_0004_moves_a_stored_job_into_one_spec_and_its_checkpoint_bytes_into_the_store(tmp_path):
    """A database at 0003 with a job and a checkpoint upgrades with nothing lost: the option columns
    become the job's spec, the payload moves to checkpoint_blobs."""
    from alembic import command

    from rltrain_service.db.migrate import alembic_config, upgrade_to_head
    from rltrain_service.jobs.checkpoint_store import checkpoint_store, read_verified
    from rltrain_service.spec import JobSpec

    url = f"sqlite:///{tmp_path / 'old.db'}"
    command.upgrade(alembic_config(url), "0003")
    old = Database(url)
    with old.engine.begin() as conn:
        conn.execute(text(
            "INSERT INTO jobs (id, status, agent, env, env_kwargs, hyperparameters, seed, total_timesteps, "
            "total_episodes, eval_every_timesteps, eval_episodes, stop_on_eval_return, solved_return, "
            "checkpoint_every_timesteps, checkpoint_every_seconds, checkpoint_keep_last, name, tags, priority, "
            "created_at, attempts, cancel_requested, progress_timesteps, progress_episodes, solved, last_seq, "
            "owner, pause_requested, time_limit_seconds, running_seconds) VALUES ('job_old', 'succeeded', "
            "'q_learning', 'GridWorld-v0', '{\"size\": 4}', '{\"gamma\": 0.9}', 7, NULL, 50, 5000, 10, NULL, 9.0, "
            "NULL, 30.0, 3, 'old run', '[\"a\"]', 2, '2026-12-01 00:00:00', 1, 0, 100, 50, 1, 3, 'alice', 0, "
            "60.0, 1.5)"))
        conn.execute(text(
            "INSERT INTO checkpoints (id, job_id, kind, timestep, episode, eval_return, sha256, size_bytes, "
            "created_at, payload) VALUES ('ckpt_old', 'job_old', 'final', 100, 50, NULL, "
            "'2cf24dba5fb0a30e26e83b2ac5b9e29e1b161e5c1fa7425e73043362938b9824', 5, '2026-12-01 00:00:00', "
            "X'68656c6c6f')"))
        conn.execute(text("INSERT INTO events (job_id, seq, type, time, data) VALUES "
                          "('job_old', 1, 'status', '2026-12-01 00:00:00', '{\"status\": \"queued\"}')"))
    old.dispose()
    upgrade_to_head(url)
    new = Database(url)
    try:
        with new.read() as session:
            row = session.scalar(select(Job).where(Job.id == "job_old"))
            # Recreating ``jobs`` (SQLite's way to drop columns) must not cascade into its events.
            events = session.scalars(select(Event).where(Event.job_id == "job_old")).all()
        assert [(e.seq, e.superseded) for e in events] == [(1, False)]
        spec = JobSpec.model_validate(row.spec)
        assert (spec.agent, spec.env, spec.seed, spec.total_episodes, spec.name, spec.tags, spec.priority) == (
            "q_learning", "GridWorld-v0", 7, 50, "old run", ["a"], 2)
        assert (spec.env_kwargs, spec.hyperparameters, spec.time_limit_seconds, spec.solved_return) == (
            {"size": 4}, {"gamma": 0.9}, 60.0, 9.0)
        assert (spec.eval.every_timesteps, spec.checkpoint.every_seconds, spec.checkpoint.keep_last) == (5000, 30.0, 3)
        assert read_verified(checkpoint_store(new), "ckpt_old", hashlib.sha256(b"hello").hexdigest()) == b"hello"
    finally:
        new.dispose()


def test_migration_0011_builds_the_packed_series_of_the_metrics_stored_before_it(unmigrated_database_url):
    """A database at 0010 with metric events (several pages of them, superseded ones, other kinds and
    non-numeric values among them) upgrades to chunks whose series are those events' values."""
    from alembic import command
    from sqlalchemy import insert

    from rltrain_service.db.migrate import alembic_config, upgrade_to_head
    from rltrain_service.db.models import EVENTS, METRIC_CHUNKS, utcnow
    from rltrain_service.jobs.resolve import resolve_job
    from rltrain_service.jobs.series import read_series
    from rltrain_service.jobs.store import new_job_row
    from rltrain_service.settings import Settings
    from rltrain_service.spec import JobCreate

    from .factories import gridworld_spec

    url = unmigrated_database_url
    command.upgrade(alembic_config(url), "0010")
    old = Database(url)
    spec = resolve_job(JobCreate.model_validate(gridworld_spec()), Settings())
    expected: dict[str, list[tuple[int, float]]] = {"a": [], "b": []}
    with old.write() as session:
        jobs = [new_job_row(spec, owner="alice"), new_job_row(spec, owner="alice")]
        session.add_all(jobs)
        session.flush()
        rows = []
        for seq in range(1, 25_001):  # two pages of events (20,000 each), three chunks (8,192 points each)
            superseded = 15_000 < seq <= 16_000
            rows.append({"job_id": jobs[0].id, "seq": seq, "type": "metric", "kind": "episode", "timestep": seq * 3,
                         "episode": seq, "time": utcnow(), "superseded": superseded,
                         "data": {"values": {"return": seq / 4, "flag": True}}})
            if not superseded:
                expected["a"].append((seq * 3, seq / 4))
        rows.append({"job_id": jobs[0].id, "seq": 25_001, "type": "metric", "kind": "eval", "timestep": 1,
                     "episode": 1, "time": utcnow(), "superseded": False, "data": {"values": {"return": 99.0}}})
        rows.append({"job_id": jobs[0].id, "seq": 25_002, "type": "status", "kind": None, "timestep": None,
                     "episode": None, "time": utcnow(), "superseded": False, "data": {"status": "running"}})
        for seq in range(1, 301):
            rows.append({"job_id": jobs[1].id, "seq": seq, "type": "metric", "kind": "episode", "timestep": seq,
                         "episode": seq, "time": utcnow(), "superseded": False, "data": {"values": {"return": -seq}}})
            expected["b"].append((seq, float(-seq)))
        session.execute(insert(EVENTS), rows)
        ids = {"a": jobs[0].id, "b": jobs[1].id}
    old.dispose()
    upgrade_to_head(url)
    new = Database(url)
    try:
        for key, job_id in ids.items():
            series = read_series(new, job_id, "episode", "return", 10**9)
            assert list(zip(series.timestep, series.value, strict=True)) == expected[key]
        assert read_series(new, ids["a"], "eval", "return", 100).value == [99.0]
        assert read_series(new, ids["a"], "episode", "flag", 100).points == 0
        with new.read() as session:
            sizes = session.execute(select(METRIC_CHUNKS.c.points).where(
                METRIC_CHUNKS.c.job_id == ids["a"], METRIC_CHUNKS.c.kind == "episode")
                .order_by(METRIC_CHUNKS.c.first_seq)).scalars().all()
        assert sizes == [8192, 8192, 24_000 - 2 * 8192]
    finally:
        new.dispose()


def test_the_polling_write_lock_takes_the_same_lock_as_plain_begin_immediate(tmp_path):
    """``take_write_lock`` (the fast path) against ``BEGIN IMMEDIATE`` under the busy timeout (the plain
    version): both wait for another writer and get the lock once it is released; both fail with the
    same error when it is held past the timeout; and a lock either holds keeps the other out."""
    import sqlite3
    import threading

    from sqlalchemy.exc import OperationalError

    from rltrain_service.db.engine import take_write_lock

    path = tmp_path / "locks.db"
    sqlite3.connect(path).execute("PRAGMA journal_mode=WAL").close()

    def plain(raw, timeout: float) -> None:
        raw.execute(f"PRAGMA busy_timeout={int(timeout * 1000)}")
        try:
            raw.execute("BEGIN IMMEDIATE")
        except sqlite3.OperationalError as exc:
            raise OperationalError("BEGIN IMMEDIATE", None, exc) from exc

    for take in (plain, take_write_lock):
        holder = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
        waiter = sqlite3.connect(path, isolation_level=None)
        holder.execute("BEGIN IMMEDIATE")
        with pytest.raises(OperationalError, match="database is locked"):
            take(waiter, 0.2)
        threading.Timer(0.3, lambda h=holder: h.execute("ROLLBACK")).start()
        started = time.monotonic()
        take(waiter, 5.0)  # waits for the release, then holds the lock
        assert 0.2 < time.monotonic() - started < 2.0
        other = sqlite3.connect(path, isolation_level=None)
        with pytest.raises(OperationalError):
            take_write_lock(other, 0.1)
        waiter.execute("ROLLBACK")
        for c in (holder, waiter, other):
            c.close()


def test_writers_in_one_process_take_turns_before_asking_sqlite_for_its_lock(tmp_path, monkeypatch):
    """A second write in the same process waits asleep for the first instead of polling SQLite's lock
    (every poll takes the GIL from the thread that holds it: under load that was POST /jobs' tail), and
    when the first holds on past the lock timeout, the second fails as a transient fault, as it would
    waiting on another process."""
    import threading

    from rltrain_service.db import engine
    from rltrain_service.db.faults import transient_reason
    from rltrain_service.db.migrate import upgrade_to_head

    url = f"sqlite:///{tmp_path / 'turns.db'}"
    upgrade_to_head(url)
    db = Database(url, lock_timeout=0.5)
    asked: list[str] = []
    real_take = engine.take_write_lock
    monkeypatch.setattr(engine, "take_write_lock", lambda raw, timeout, **kw: (
        asked.append(threading.current_thread().name), real_take(raw, timeout, **kw)))
    holding, release = threading.Event(), threading.Event()

    def first() -> None:
        with db.write() as session:
            session.execute(text("SELECT 1"))  # a session begins (and takes the lock) at its first statement
            holding.set()
            release.wait(5)

    def second(outcome: list[object]) -> None:
        try:
            with db.write() as session:
                session.execute(text("SELECT 1"))
                outcome.append("wrote")
        except Exception as exc:  # noqa: BLE001 - the test inspects it
            outcome.append(exc)

    holder = threading.Thread(target=first, name="first")
    holder.start()
    assert holding.wait(5)
    outcome: list[object] = []
    waiter = threading.Thread(target=second, args=(outcome,), name="second")
    waiter.start()
    waiter.join(5)
    assert asked == ["first"]  # the second never asked SQLite while the first held the lock
    assert len(outcome) == 1 and transient_reason(outcome[0]) == "the database is locked by another process"

    outcome.clear()
    waiter = threading.Thread(target=second, args=(outcome,), name="second")
    waiter.start()
    time.sleep(0.1)
    release.set()
    holder.join(5)
    waiter.join(5)
    assert outcome == ["wrote"] and asked == ["first", "second"]
    db.dispose()


def test_a_write_waits_at_most_the_lock_timeout_in_all_for_its_turn_and_sqlites_lock(tmp_path):
    """Another process holds SQLite's write lock; two writes of this process start together. The second
    waits for its turn while the first waits for the lock: both give up after one lock timeout, not the
    second after two (its turn, then the lock again); the connection keeps its busy timeout."""
    import sqlite3
    import threading

    from rltrain_service.db.faults import transient_reason
    from rltrain_service.db.migrate import upgrade_to_head

    path = tmp_path / "deadline.db"
    upgrade_to_head(f"sqlite:///{path}")
    db = Database(f"sqlite:///{path}", lock_timeout=1.0)
    other_process = sqlite3.connect(path, isolation_level=None)
    other_process.execute("BEGIN IMMEDIATE")
    outcomes: dict[str, tuple[float, object]] = {}

    def write(name: str) -> None:
        started = time.monotonic()
        try:
            with db.write() as session:
                session.execute(text("SELECT 1"))
            outcome: object = "wrote"
        except Exception as exc:  # noqa: BLE001 - the test inspects it
            outcome = exc
        outcomes[name] = (time.monotonic() - started, outcome)

    threads = [threading.Thread(target=write, args=(name,)) for name in ("first", "second")]
    for thread in threads:
        thread.start()
        time.sleep(0.05)
    for thread in threads:
        thread.join(10)
    other_process.rollback()
    for name, (elapsed, outcome) in outcomes.items():
        assert transient_reason(outcome) == "the database is locked by another process", (name, outcome)
        assert elapsed < 1.5, f"the {name} write gave up after {elapsed:.2f} s (lock timeout 1 s)"
    with db.engine.connect() as connection:
        assert connection.exec_driver_sql("PRAGMA busy_timeout").scalar() == 1000
    with db.write() as session:  # and the lock, free again, is taken at once
        session.execute(text("SELECT 1"))
    db.dispose()
