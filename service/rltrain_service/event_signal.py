"""Word that a job's events were committed, from whichever process wrote them, to the API process that
streams them: one mechanism per database backend, the same for every writer.

* **PostgreSQL**: the writing transaction itself sends ``NOTIFY rltrain_events, '<job id> <last seq>'``
  (PostgreSQL delivers it at commit, and never for a rolled-back write); the API ``LISTEN``s on one
  connection of its own. A worker on another machine wakes sockets as fast as a local one.
* **SQLite** (one machine): each API process binds a Unix datagram socket in the folder beside the
  database file (``rltrain.db.events/``); after the commit the writer sends the same line to every
  socket there. Every process on the machine (``serve``'s workers, a separate ``rltrain worker``, the API
  itself) signals the same way, and nothing has to be handed from process to process.
* The API's poll of ``jobs.last_seq`` (``events_poll_interval``) is only the fallback: a lost line (a full
  socket buffer, a listener reconnecting) costs latency, never an event.

A line is a hint: the event feed wakes the job's sockets, and they read the events from the database.
A writer never blocks on, or fails because of, a signal.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import os
import secrets
import socket
from collections.abc import Callable, Mapping
from pathlib import Path

from sqlalchemy import text
from sqlalchemy.engine import make_url

log = logging.getLogger("rltrain.api")

CHANNEL = "rltrain_events"
#: One statement for every job a transaction appended to (a group's N seeds: one round trip, not N).
NOTIFY = text(f"SELECT pg_notify('{CHANNEL}', line) FROM unnest(CAST(:lines AS text[])) AS line")
_MAX_SOCKET_PATH = 100  # sun_path holds 108 bytes on Linux, 104 on macOS
_SOCKET_NAME_LENGTH = 16  # "<pid>-<6 hex>", at most

OnEvents = Callable[[str, int], None]


def encode_line(job_id: str, seq: int) -> str:
    return f"{job_id} {seq}"


def parse_line(line: str) -> tuple[str, int] | None:
    job_id, _, seq = line.strip().partition(" ")
    try:
        return (job_id, int(seq)) if job_id else None
    except ValueError:
        return None


def local_socket_dir(database_url: str) -> Path | None:
    """The folder of a SQLite database's signal sockets (beside its file), or None (not a file database,
    or a path too long for a Unix socket: the poll alone serves it)."""
    url = make_url(database_url)
    if url.get_backend_name() != "sqlite" or not url.database or url.database == ":memory:":
        return None
    database = Path(url.database).expanduser().resolve()
    folder = database.with_name(database.name + ".events")
    return folder if len(os.fsencode(folder)) + 1 + _SOCKET_NAME_LENGTH <= _MAX_SOCKET_PATH else None


class LocalSender:
    """The SQLite writers' side: after each commit with events, one datagram per job to each listening
    API's socket."""

    def __init__(self, folder: Path):
        self.folder = folder
        self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._socket.setblocking(False)

    def __call__(self, last_seqs: Mapping[str, int]) -> None:
        try:
            targets = [entry.path for entry in os.scandir(self.folder)]
        except OSError:  # no API has listened here yet: the poll finds the events
            return
        lines = [encode_line(job_id, seq).encode() for job_id, seq in last_seqs.items()]
        for target in targets:
            for line in lines:
                try:
                    self._socket.sendto(line, target)
                except ConnectionRefusedError:  # a socket left by an API that is gone
                    with contextlib.suppress(OSError):
                        os.unlink(target)
                    break
                except OSError:  # that API is behind (its buffer is full): its poll still finds it
                    break

    def close(self) -> None:
        self._socket.close()


def commit_signal_for(database_url: str) -> LocalSender | None:
    """What a Database calls after a commit with events: the local sockets for SQLite; nothing for
    PostgreSQL, whose transactions NOTIFY by themselves (nor where Unix datagram sockets do not exist)."""
    folder = local_socket_dir(database_url)
    if folder is None or not hasattr(socket, "AF_UNIX"):
        return None
    try:
        return LocalSender(folder)
    except OSError:
        return None


class LocalListener:
    """The API's side for SQLite: binds a socket of its own in the folder and hands each line to
    ``on_events``. Several API processes on one database each get theirs."""

    def __init__(self, folder: Path, on_events: OnEvents):
        self.folder, self.on_events = folder, on_events
        self.path = folder / f"{os.getpid()}-{secrets.token_hex(3)}"
        self._socket: socket.socket | None = None

    async def start(self) -> None:
        self.folder.mkdir(mode=0o700, exist_ok=True)  # only this user's processes may signal
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        try:
            sock.bind(str(self.path))
        except OSError as exc:
            sock.close()
            level = logging.WARNING if exc.errno != errno.EADDRINUSE else logging.ERROR
            log.log(level, "event signal: cannot bind %s (%s); events are found by polling", self.path, exc)
            return
        os.chmod(self.path, 0o600)
        sock.setblocking(False)
        self._socket = sock
        asyncio.get_running_loop().add_reader(sock.fileno(), self._readable)

    def _readable(self) -> None:
        assert self._socket is not None
        while True:
            try:
                data = self._socket.recv(4096)
            except (BlockingIOError, InterruptedError):
                return
            parsed = parse_line(data.decode(errors="replace"))
            if parsed is not None:
                self.on_events(*parsed)

    async def stop(self) -> None:
        if self._socket is not None:
            asyncio.get_running_loop().remove_reader(self._socket.fileno())
            self._socket.close()
            self._socket = None
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()


class PostgresListener:
    """The API's side for PostgreSQL: one connection that LISTENs, reconnecting after a failure (the
    poll covers what is missed meanwhile)."""

    def __init__(self, database_url: str, on_events: OnEvents):
        url = make_url(database_url).set(drivername="postgresql")
        self.conninfo = url.render_as_string(hide_password=False)
        self.on_events = on_events
        self.listening = asyncio.Event()
        self._task: asyncio.Task[None] | None = None

    async def start(self) -> None:
        self._task = asyncio.create_task(self._run())

    async def _run(self) -> None:
        import psycopg

        failures = 0
        while True:
            try:
                async with await psycopg.AsyncConnection.connect(self.conninfo, autocommit=True) as connection:
                    await connection.execute(f"LISTEN {CHANNEL}")
                    self.listening.set()
                    failures = 0
                    async for notify in connection.notifies():
                        parsed = parse_line(notify.payload)
                        if parsed is not None:
                            self.on_events(*parsed)
            except asyncio.CancelledError:
                raise
            except Exception:
                self.listening.clear()
                failures += 1
                log.warning("event listener: LISTEN %s failed; events are found by polling until it is back",
                            CHANNEL, exc_info=failures == 1)
                await asyncio.sleep(min(0.5 * 2**failures, 10.0))

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task


def listener_for(database_url: str, on_events: OnEvents) -> LocalListener | PostgresListener | None:
    """The API's listener for this database's backend, or None (the poll alone)."""
    if make_url(database_url).get_backend_name() == "postgresql":
        return PostgresListener(database_url, on_events)
    folder = local_socket_dir(database_url)
    if folder is None or not hasattr(socket, "AF_UNIX"):
        log.warning("event signal: no local socket for %s; events are found by polling", database_url)
        return None
    return LocalListener(folder, on_events)
