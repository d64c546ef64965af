"""More API processes for ``rltrain serve`` (``RLTRAIN_API_PROCESSES``): one event loop is one core.

``serve`` binds one listening socket per API process on the same port (``SO_REUSEPORT``), and keeps
them: process 0 is ``serve`` itself, each extra process accepts on its own, and the kernel spreads new
connections evenly over them. (With all of them accepting on one shared socket, GET p99 under load did
not improve on one process; with a socket each it did: docs/benchmarks.md, eighteenth session.) A
connection the kernel gives to an extra process that is restarting waits in its socket's backlog for the
replacement, which takes over the same socket. Off Linux every process accepts on one shared socket.

Everything the processes must agree on lives in the database (the queue, the per-minute submission
budget, the active-job limit, revoked keys) or travels by the backend's event signal (event_signal.py:
every API process has its own socket or ``LISTEN``); the extra processes wake ``serve``'s workers
through the pool's shared event, and only ``serve`` itself runs the sweep scheduler. An extra process
that dies is replaced; one whose parent is gone (``kill -9`` of ``serve``) stops by itself.
"""

from __future__ import annotations

import gc
import logging
import multiprocessing as mp
import os
import signal
import socket
import sys
import threading
import time
from typing import Any

from rltrain_service.settings import Settings

log = logging.getLogger("rltrain.api")

def uvicorn_config(app: Any, settings: Settings) -> Any:
    """The one uvicorn configuration of every API process."""
    import uvicorn

    # Events are small JSON messages: compressing each one for each socket cost the API more CPU than the
    # WebSocket handling itself (docs/benchmarks.md), for a few bytes saved on a local network.
    # A stop drains requests for at most the grace period, then closes what lingers (a stalled client, an
    # unread download) so that nothing holds the process past a container's or systemd's stop timeout.
    return uvicorn.Config(app, host=settings.host, port=settings.port, log_level="warning",
                          ws_per_message_deflate=settings.ws_compression,
                          timeout_graceful_shutdown=settings.shutdown_grace_seconds)


def uvicorn_server(config: Any) -> Any:
    """uvicorn's server without its own signal handling: uvicorn re-raises SIGTERM after shutting down,
    which would kill `serve` before it could stop its workers and exit 0."""
    import contextlib
    from collections.abc import Iterator

    import uvicorn

    class Server(uvicorn.Server):
        @contextlib.contextmanager
        def capture_signals(self) -> Iterator[None]:
            yield

    return Server(config)


def listening_sockets(settings: Settings, count: int) -> list[socket.socket]:
    """``count`` sockets listening on the configured host and port, one per API process (see above); off
    Linux one shared socket, ``count`` times. A port already in use is an OSError, as
    with one process: the probe binds it alone first, so no other service's sockets join ours."""
    family = socket.AF_INET6 if ":" in settings.host else socket.AF_INET
    probe = socket.socket(family, socket.SOCK_STREAM)
    probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        probe.bind((settings.host, settings.port))
        port = probe.getsockname()[1]  # the port picked, for port 0
    finally:
        probe.close()
    # Elsewhere SO_REUSEPORT may exist without spreading connections (the BSDs): share one socket there.
    shared = not (sys.platform.startswith("linux") and hasattr(socket, "SO_REUSEPORT"))
    sockets = []
    for _ in range(1 if shared else count):
        sock = socket.socket(family, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if not shared:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        sock.bind((settings.host, port))
        sock.listen(2048)  # uvicorn's default backlog
        sock.set_inheritable(True)
        sockets.append(sock)
    return sockets * count if shared else sockets


def api_process_main(settings_data: dict[str, Any], listener: socket.socket, wakeup: Any, parent_pid: int,
                     name: str) -> None:
    """Entry point of one extra API process: serve ``listener`` until SIGTERM (a second one: at once) or
    until ``serve`` is gone. It runs no sweeps (``serve`` does) and wakes ``serve``'s workers through
    ``wakeup``, the pool's shared event."""
    from rltrain_service.api.app import create_app
    from rltrain_service.worker.processes import Waker, watch_parent

    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {name} %(levelname)s %(message)s")
    settings = Settings(**{**settings_data, "run_sweeps": False})
    server = uvicorn_server(uvicorn_config(create_app(settings, on_job_queued=Waker(wakeup)), settings))

    def request_exit(*_: object) -> None:
        if server.should_exit:
            server.force_exit = True
        server.should_exit = True

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, request_exit)

    watch_parent(parent_pid, request_exit, settings.shutdown_grace_seconds + 5)
    gc.collect()
    gc.freeze()  # what the imports left lives as long as the process: out of the cyclic collector's scans
    server.run(sockets=[listener])


class ApiProcesses:
    """The extra API processes of one ``serve``, one per socket, supervised: one that exits while serving
    is replaced on its socket."""

    def __init__(self, settings: Settings, listeners: list[socket.socket], wakeup: Any):
        self.settings, self.listeners, self.wakeup = settings, listeners, wakeup
        self._ctx = mp.get_context("spawn")
        self._processes: list[mp.process.BaseProcess] = []
        self._stopping = threading.Event()
        self._started = 0

    def _spawn(self, listener: socket.socket) -> mp.process.BaseProcess:
        self._started += 1
        name = f"api-{self._started}"
        args = (self.settings.model_dump(mode="json"), listener, self.wakeup, os.getpid(), name)
        process = self._ctx.Process(target=api_process_main, args=args, name=name)
        process.start()
        return process

    def start(self) -> None:
        self._processes = [self._spawn(listener) for listener in self.listeners]
        threading.Thread(target=self._supervise, daemon=True, name="api-supervisor").start()

    def _supervise(self) -> None:
        while not self._stopping.wait(1.0):
            for i, process in enumerate(self._processes):
                if not process.is_alive() and not self._stopping.is_set():
                    log.warning("%s exited with code %s; starting a replacement", process.name, process.exitcode)
                    self._processes[i] = self._spawn(self.listeners[i])

    def stop(self, force: bool = False) -> None:
        """SIGTERM each: they drain as ``serve`` does. Again with ``force``: they stop at once."""
        if self._stopping.is_set() and not force:
            return
        self._stopping.set()
        for process in self._processes:
            if process.is_alive() and process.pid:
                os.kill(process.pid, signal.SIGTERM)

    def join(self) -> None:
        """Wait for each to exit, for the grace period and a little more; then kill it."""
        deadline = time.monotonic() + self.settings.shutdown_grace_seconds + 5
        for process in self._processes:
            process.join(max(deadline - time.monotonic(), 0.1))
            if process.is_alive():
                log.warning("%s did not stop in time; killing it", process.name)
                process.kill()
                process.join(1.0)
