"""The pool of worker processes that ``rltrain serve`` runs: they take jobs and stop cleanly when asked."""

from __future__ import annotations

import time

from rltrain_service.worker.processes import WorkerPool

from .factories import add_job, wait_until_succeeded


def test_idle_workers_stop_at_once_when_asked(settings, db):
    # A minute's poll: an idle worker sits in its wait for the wake-up event when the stop comes.
    pool = WorkerPool(settings.model_copy(update={"poll_interval": 60.0, "warm_up": False}), count=2)
    pool.start()
    try:
        job = add_job(db, total_episodes=1)
        pool.job_queued()
        wait_until_succeeded(db, job.id, 60, "the pool's workers did not run the job")
        time.sleep(0.5)  # both workers are back in their wait
    finally:
        started = time.monotonic()
        pool.stop(timeout=20)
        took = time.monotonic() - started
    assert [p.exitcode for p in pool._processes] == [0, 0]  # they exited themselves, not killed
    assert took < 10


def test_a_worker_asked_to_stop_while_it_starts_exits_cleanly(settings):
    # Stopped at once, the workers are still loading torch: each exits by itself, not by the signal's
    # default action (exit code -15), and without waiting to finish starting up.
    pool = WorkerPool(settings.model_copy(update={"warm_up": False}), count=2)
    pool.start()
    started = time.monotonic()
    pool.stop(timeout=20)
    took = time.monotonic() - started
    assert [p.exitcode for p in pool._processes] == [0, 0]
    assert took < 15
