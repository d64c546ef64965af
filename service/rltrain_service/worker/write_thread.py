"""The thread a worker process writes its metrics and checkpoints from, at the priority it started with.

A worker process runs below the API's priority (the ``worker_nice`` setting), so that training yields the
CPU to requests. But a write transaction holds SQLite's one write lock, and written from the niced
training thread, a batch of metrics that takes 12 ms alone held the lock p50 16-36 / max 68-270 ms while
the API kept both cores busy, and the API's submissions waited for it as long (priority inversion;
docs/benchmarks.md, sixteenth session). On Linux a nice value belongs to a thread, so ``start()``, called
before the process lowers its priority, starts one thread that keeps the priority the process started
with, and ``run(write)`` runs each of the worker's metric and checkpoint writes there while the training
thread waits for it, as it waited for its own write before: the same order, the same results and errors.
Without ``start()`` (a process that is not niced, a test, a Ray actor), or where the nice value is the
process's (macOS), ``run`` writes in the calling thread, or on a thread niced like it: nothing changes.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

T = TypeVar("T")

_pool: ThreadPoolExecutor | None = None


def start() -> None:
    """Start this process's write thread now, at the calling thread's priority (idempotent)."""
    global _pool
    if _pool is None:
        pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="db-writer")
        pool.submit(lambda: None).result()  # the thread exists from here on, with today's nice value
        _pool = pool


def run(write: Callable[[], T]) -> T:
    """``write()`` on the write thread if one was started, else in this thread; its result or its error."""
    pool = _pool
    if pool is None:
        return write()
    return pool.submit(write).result()


def stop() -> None:
    """Stop the write thread once its current write is done; later writes run in their caller."""
    global _pool
    pool, _pool = _pool, None
    if pool is not None:
        pool.shutdown(wait=True)
