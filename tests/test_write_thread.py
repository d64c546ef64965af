"""A niced worker's database writes run on a thread that kept the process's first priority
(worker/write_thread.py), so a worker holding SQLite's lock is not starved by the API it yields to."""

from __future__ import annotations

import multiprocessing
import os
import sys
import threading

import pytest

from rltrain_service.worker import write_thread

LINUX_ONLY = pytest.mark.skipif(sys.platform != "linux", reason="a nice value is a thread's own on Linux only")


def _priorities(queue) -> None:  # in a fresh process: it lowers its priority as a worker process does
    write_thread.start()
    os.nice(5)
    try:
        queue.put((os.getpriority(os.PRIO_PROCESS, 0),
                   write_thread.run(lambda: os.getpriority(os.PRIO_PROCESS, 0))))
    finally:
        write_thread.stop()


@LINUX_ONLY
def test_writes_run_at_the_priority_the_process_had_before_it_lowered_it():
    started_at = os.getpriority(os.PRIO_PROCESS, 0)
    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    process = context.Process(target=_priorities, args=(queue,))
    process.start()
    training, writing = queue.get(timeout=60)
    process.join(30)
    assert process.exitcode == 0
    assert training == min(started_at + 5, 19) and writing == started_at


def test_a_write_runs_on_the_write_thread_and_hands_back_its_result_or_its_error():
    from rltrain_service.worker.hooks import JobHooks

    seen: list[str] = []
    hooks = JobHooks.__new__(JobHooks)  # only what _write reads
    hooks.claim, hooks.retry_seconds = type("Claim", (), {"job_id": "job_x"})(), 1.0
    write_thread.start()
    try:
        hooks._write("a test write", lambda: seen.append(threading.current_thread().name))
        assert write_thread.run(lambda: 41 + 1) == 42
        with pytest.raises(ValueError, match="refused"):
            write_thread.run(lambda: (_ for _ in ()).throw(ValueError("refused")))
    finally:
        write_thread.stop()
    assert seen and seen[0].startswith("db-writer")
    hooks._write("after stop", lambda: seen.append(threading.current_thread().name))
    assert seen[-1] == threading.current_thread().name  # no write thread: the caller writes
