"""The pool of worker processes that ``rltrain serve`` runs: they take jobs and stop cleanly when asked."""

from __future__ import annotations

import os
import signal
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
    assert [p.exitcode for p in pool.processes] == [0, 0]  # they exited themselves, not killed
    assert took < 10


def test_a_worker_asked_to_stop_while_it_starts_exits_cleanly(settings):
    # Stopped at once, the workers are still loading torch: each exits by itself, not by the signal's
    # default action (exit code -15), and without waiting to finish starting up.
    pool = WorkerPool(settings.model_copy(update={"warm_up": False}), count=2)
    pool.start()
    started = time.monotonic()
    pool.stop(timeout=20)
    took = time.monotonic() - started
    assert [p.exitcode for p in pool.processes] == [0, 0]
    assert took < 15


def test_a_replaced_worker_keeps_its_slot_and_so_its_gpu(settings):
    # Slot i trains ``auto`` and ``cuda`` jobs on GPU i mod the GPUs it sees (agents/device.py): a
    # replacement takes the dead worker's slot, so the pool stays spread over the GPUs.
    pool = WorkerPool(settings.model_copy(update={"warm_up": False}), count=3)
    pool.start()
    try:
        assert pool.slots == [0, 1, 2]
        first = pool.processes
        deadline = time.monotonic() + 30
        while not all(p.pid for p in first) and time.monotonic() < deadline:
            time.sleep(0.1)
        os.kill(first[1].pid, signal.SIGKILL)
        while pool.processes[1] is first[1] and time.monotonic() < deadline:
            time.sleep(0.1)
        assert pool.processes[1] is not first[1], "the supervisor did not replace the killed worker"
        assert pool.processes[0] is first[0] and pool.processes[2] is first[2]
        assert pool.slots == [0, 1, 2]
    finally:
        pool.stop(timeout=20)


def _sleep_on(event, ready) -> None:  # a stand-in for an idle worker, in its wait for the wake-up event
    ready.set()
    event.wait(120)


def test_a_submission_never_waits_for_a_stopped_idle_worker(settings):
    """``job_queued`` runs in the API's event loop. A multiprocessing Event's ``set()`` waits until every
    process asleep on it has woken: with an idle worker stopped (SIGSTOP, a frozen cgroup) it blocked, and the
    whole API with it. It must return at once, and the worker must still be woken once it runs again."""
    import multiprocessing as mp
    import threading

    pool = WorkerPool(settings, count=0)
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    sleeper = ctx.Process(target=_sleep_on, args=(pool.wakeup, ready))
    sleeper.start()
    try:
        assert ready.wait(30)
        time.sleep(0.5)  # asleep in its wait
        os.kill(sleeper.pid, signal.SIGSTOP)
        calls = threading.Thread(target=lambda: [pool.job_queued() for _ in range(3)], daemon=True)
        started = time.monotonic()
        calls.start()
        calls.join(2)
        assert not calls.is_alive(), "job_queued() blocked on the stopped worker"
        assert time.monotonic() - started < 0.5
        os.kill(sleeper.pid, signal.SIGCONT)
        sleeper.join(10)
        assert sleeper.exitcode == 0  # it was woken, long before its 120 s
    finally:
        if sleeper.is_alive():
            os.kill(sleeper.pid, signal.SIGCONT)
            sleeper.kill()
