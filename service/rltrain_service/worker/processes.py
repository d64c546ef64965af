"""Worker processes: start N, replace any that dies, stop them all on shutdown.

Each worker is a separate OS process (``spawn``, so no state is inherited from the API process) that
finds jobs only through the database.
"""

from __future__ import annotations

import gc
import logging
import multiprocessing as mp
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from rltrain_service.settings import Settings, load_plugins

log = logging.getLogger("rltrain.workers")


#: How often a child process (a worker, an extra API process) checks that the process that started it is there.
PARENT_CHECK_SECONDS = 0.5
#: A worker whose parent died stops as on SIGTERM (checkpoint, requeue); if that takes longer, it exits anyway.
ORPHAN_EXIT_SECONDS = 20.0


def watch_parent(parent_pid: int, stop: Callable[[], None], exit_after: float) -> None:
    """Call ``stop()`` once the process that started this one is gone (``kill -9`` of ``serve`` or of
    ``rltrain worker``): no child runs on unsupervised. Should the stop take longer than ``exit_after``
    seconds, the process exits anyway (a worker's job then comes back through its lease)."""

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(PARENT_CHECK_SECONDS)
        log.warning("the process that started this one (%d) is gone; stopping", parent_pid)
        stop()
        time.sleep(exit_after)
        log.error("still running %.0f s after its parent died; exiting", exit_after)
        os._exit(1)

    threading.Thread(target=watch, name="watch-parent", daemon=True).start()


def worker_process_main(settings_data: dict[str, Any], name: str, wakeup: Any = None,
                        parent_pid: int | None = None, ready: Any = None, gpu_slot: int = 0) -> None:
    """Entry point of one worker process. ``wakeup`` (a multiprocessing Event) is set when a job is
    queued, so an idle worker claims it at once instead of at its next poll. (Its commits tell the API
    by the database's own signal, event_signal.py.) ``ready`` is set once a SIGTERM would stop it
    cleanly: before that, the signal's default action kills it. ``gpu_slot``: its place in its pool,
    which picks the GPU its ``auto`` and ``cuda`` jobs train on (agents/device.py)."""
    shutdown = threading.Event()

    def request_shutdown(*_: object) -> None:
        shutdown.set()
        if wakeup is not None:
            # End an idle wait now, from another thread: the handler runs on the main thread, which is
            # usually inside ``wakeup.wait()``, and a multiprocessing Event's set() blocks until every
            # waiter has woken, so calling it here would wait for itself (the pool then killed the
            # worker after 25 s).
            threading.Thread(target=wakeup.set, name="wake-on-shutdown", daemon=True).start()

    # First of all, so that a stop asked while the worker is still loading torch ends it cleanly.
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, request_shutdown)
    if ready is not None:
        ready.set()
    # Size the native thread pools (OpenMP, OpenBLAS, MKL) before numpy and torch load them: pools as
    # wide as the machine, in every worker at once, spin against each other and slow training.
    threads = str(settings_data.get("torch_threads", 1))
    for variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(variable, threads)
    import torch

    from rltrain_service.agents.device import use_gpu_slot
    from rltrain_service.worker import write_thread
    from rltrain_service.worker.runner import Worker
    from rltrain_service.worker.warmup import warm_up

    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {name} %(levelname)s %(message)s")
    settings = Settings(**settings_data)
    if settings.worker_nice and hasattr(os, "nice"):
        # Training takes every cycle it is given; the API beside it must answer in milliseconds. Below the
        # API's priority, workers still get every cycle the API leaves (docs/benchmarks.md: under load,
        # GET p99 498 -> ... ms on 2 cores). Its database writes keep today's priority (worker/write_thread.py).
        write_thread.start()
        os.nice(settings.worker_nice)
    torch.set_num_threads(settings.torch_threads)
    use_gpu_slot(gpu_slot)
    load_plugins(settings)
    if shutdown.is_set():  # asked to stop while starting: it holds no job yet
        return
    if parent_pid is not None:
        # Its job is checkpointed and handed back as on SIGTERM.
        watch_parent(parent_pid, request_shutdown, ORPHAN_EXIT_SECONDS)
    if settings.warm_up:
        warm_up()
    # Everything alive now (torch, Gymnasium, SQLAlchemy, the warm-up's leftovers) lives as long as the
    # process: move it out of the cyclic collector's view, so that the full collections a job's
    # allocations trigger scan only the job's objects. Measured: the same PPO job ran ~10% slower
    # under Worker.run_one than under run_training until this (docs/benchmarks.md).
    gc.collect()
    gc.freeze()
    worker = Worker(settings, shutdown, wakeup=wakeup, limit_memory=True)
    for sig in (signal.SIGTERM, signal.SIGINT):  # again: the Ray executor's ray.init installs its own
        signal.signal(sig, request_shutdown)
    worker.run()


class Waker:
    """Sets a multiprocessing Event (the pool's ``wakeup``) without ever blocking the caller.

    ``Event.set()`` waits until every process sleeping on the event has woken (its Condition's
    ``notify_all``), so called in the API's event loop it held every request until an idle, niced worker
    got the CPU, and for as long as one was stopped (SIGSTOP, a frozen cgroup): the whole API hung. A call
    here only marks a wake-up due; one thread per process does the ``set()``, coalescing the calls that
    arrive meanwhile into one."""

    def __init__(self, event: Any):
        self.event = event
        self._due = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def __call__(self) -> None:
        self._due.set()
        if self._thread is None:
            with self._lock:
                if self._thread is None:
                    self._thread = threading.Thread(target=self._run, name="wake-workers", daemon=True)
                    self._thread.start()

    def _run(self) -> None:
        while True:
            self._due.wait()
            self._due.clear()
            self.event.set()


@dataclass
class _Member:
    """One worker process of a pool."""

    process: mp.process.BaseProcess
    ready: Any  # a multiprocessing Event, set once a SIGTERM stops it cleanly
    slot: int  # its place in the pool, kept by its replacement: which GPU it trains on (agents/device.py)


class WorkerPool:
    """N worker processes, supervised: one that exits while the pool runs is replaced, in its slot."""

    def __init__(self, settings: Settings, count: int):
        self.settings = settings
        self.count = count
        self._ctx = mp.get_context("spawn")
        self._members: list[_Member] = []
        self._stopping = threading.Event()
        self._supervisor: threading.Thread | None = None
        self._started = 0
        self.wakeup = self._ctx.Event()  # set when a job is queued (through ``job_queued``, which never blocks)
        self._wake = Waker(self.wakeup)

    def _spawn(self, slot: int) -> _Member:
        self._started += 1
        name = f"worker-{self._started}"
        ready = self._ctx.Event()
        args = (self.settings.model_dump(mode="json"), name, self.wakeup, os.getpid(), ready, slot)
        process = self._ctx.Process(target=worker_process_main, args=args, name=name)
        process.start()
        return _Member(process, ready, slot)

    def start(self) -> None:
        self._members = [self._spawn(slot) for slot in range(self.count)]
        self._supervisor = threading.Thread(target=self._supervise, daemon=True, name="worker-supervisor")
        self._supervisor.start()

    def _supervise(self) -> None:
        while not self._stopping.wait(1.0):
            for i, member in enumerate(self._members):
                if not member.process.is_alive() and not self._stopping.is_set():
                    log.warning("%s exited with code %s; starting a replacement", member.process.name,
                                member.process.exitcode)
                    self._members[i] = self._spawn(member.slot)

    @property
    def processes(self) -> list[mp.process.BaseProcess]:
        return [member.process for member in self._members]

    @property
    def slots(self) -> list[int]:
        return [member.slot for member in self._members]

    @property
    def pids(self) -> list[int]:
        return [p.pid for p in self.processes if p.pid is not None]

    def stop(self, timeout: float = 25.0) -> None:
        """Ask every worker to stop (their running jobs go back to the queue) and wait for them."""
        self._stopping.set()
        deadline = time.monotonic() + timeout
        members = list(self._members)  # (a replacement started as the stop began is among them)
        for member in members:
            if member.process.is_alive() and member.process.pid:
                # One still starting (spawn, imports) is given until its handler is in place: the signal's
                # default action would kill it rather than let it exit.
                member.ready.wait(max(min(deadline - time.monotonic(), 5.0), 0.0))
                member.process.terminate()
        for member in members:
            process = member.process
            process.join(max(deadline - time.monotonic(), 0.1))
            if process.is_alive():
                log.warning("%s did not stop in time; killing it", process.name)
                process.kill()
                process.join(1.0)

    def job_queued(self) -> None:
        """Wake an idle worker: a job was just queued. Returns at once (``Waker``)."""
        self._wake()

    def wait(self) -> None:
        """Block until stop() is called (from a signal handler)."""
        self._stopping.wait()
