"""Word from the worker processes of one ``rltrain serve`` to its API process: "job J's events now
end at seq S".

The API learns of new events by reading the database (``api/event_feed.py``), every
``events_poll_interval``; workers on other machines are only ever found that way. Workers that
``serve`` started share a pipe with it: after each committed transaction that appended events, a worker
writes one line per job, ``"<job id> <last seq>\\n"``, and the API's event loop, which watches the
pipe's other end, wakes that job's sockets at once, with no read of its own. Heartbeats and other
writes without events say nothing. A line only says sooner what the poll finds anyway, so losing one
costs only latency: a worker never blocks on the pipe (a full pipe means the API is behind on lines
already) and never fails because of it. One write holds whole lines and stays under ``PIPE_BUF``, so
it lands in the pipe whole or not at all.
"""

from __future__ import annotations

import asyncio
import logging
import os
import select
from collections.abc import Callable, Mapping
from multiprocessing.connection import Connection
from typing import Any

log = logging.getLogger("rltrain.api")


class CommitSignal:
    """Both ends of the pipe. Made in the ``serve`` process before its workers start; ``sender`` goes
    to each worker process (as a process argument), ``receiver`` stays with the API."""

    def __init__(self, context: Any):
        self.receiver, self.sender = context.Pipe(duplex=False)


def encode(last_seqs: Mapping[str, int]) -> list[bytes]:
    """The lines for ``{job id: last seq}``, grouped into writes of at most ``PIPE_BUF`` bytes."""
    writes, current = [], b""
    for job_id, seq in last_seqs.items():
        line = f"{job_id} {seq}\n".encode()
        if current and len(current) + len(line) > select.PIPE_BUF:
            writes.append(current)
            current = b""
        current += line
    if current:
        writes.append(current)
    return writes


class CommitNotifier:
    """The worker's end: call it with the last seqs a committed transaction wrote."""

    def __init__(self, sender: Connection):
        self._sender = sender  # kept, so its file descriptor stays open
        self._fd = sender.fileno()
        os.set_blocking(self._fd, False)

    def __call__(self, last_seqs: Mapping[str, int]) -> None:
        for data in encode(last_seqs):
            try:
                os.write(self._fd, data)
            except OSError:  # full (the API is behind) or the API is gone: the poll still finds it
                return


class LineReader:
    """Splits what the pipe gives into ``(job id, seq)`` pairs; a read may end inside a line."""

    def __init__(self) -> None:
        self._tail = b""

    def feed(self, data: bytes) -> list[tuple[str, int]]:
        lines = (self._tail + data).split(b"\n")
        self._tail = lines.pop()
        pairs = []
        for line in lines:
            job_id, _, seq = line.decode(errors="replace").partition(" ")
            try:
                pairs.append((job_id, int(seq)))
            except ValueError:
                log.warning("commit signal: ignored a malformed line %r", line[:100])
        return pairs


def watch_commits(receiver: Connection, on_events: Callable[[str, int], None]) -> Callable[[], None]:
    """Call ``on_events(job_id, last_seq)`` on the running event loop for each line a worker writes;
    return a function that stops watching."""
    loop = asyncio.get_running_loop()
    fd = receiver.fileno()
    os.set_blocking(fd, False)
    reader = LineReader()

    def readable() -> None:
        try:
            data = os.read(fd, 65536)
        except BlockingIOError:
            return
        except OSError:
            log.exception("commit signal: reading the pipe failed; events are found by polling only")
            loop.remove_reader(fd)
            return
        if not data:  # every sender closed: nothing will come any more
            loop.remove_reader(fd)
            return
        for job_id, seq in reader.feed(data):
            on_events(job_id, seq)

    loop.add_reader(fd, readable)
    return lambda: loop.remove_reader(fd)
