"""A nudge from the worker processes of one ``rltrain serve`` to its API process: "I just committed".

The API learns of new events by reading the database (``api/event_feed.py``), every
``events_poll_interval``; workers on other machines are only ever found that way. Workers that
``serve`` started share a pipe with it: after every write transaction a worker writes one byte, and
the API's event loop, which watches the pipe's other end, reads the database at once instead of at its
next tick. The byte carries no data, so losing one costs only latency: a worker never blocks on the
pipe (a full pipe means the API has wake-ups waiting already) and never fails because of it.
"""

from __future__ import annotations

import asyncio
import logging
import os
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

log = logging.getLogger("rltrain.api")


class CommitSignal:
    """Both ends of the pipe. Made in the ``serve`` process before its workers start; ``sender`` goes
    to each worker process (as a process argument), ``receiver`` stays with the API."""

    def __init__(self, context: Any):
        self.receiver, self.sender = context.Pipe(duplex=False)


class CommitNotifier:
    """The worker's end: call it after a commit."""

    def __init__(self, sender: Connection):
        self._sender = sender  # kept, so its file descriptor stays open
        self._fd = sender.fileno()
        os.set_blocking(self._fd, False)

    def __call__(self) -> None:
        try:
            os.write(self._fd, b"\0")
        except OSError:  # full (wake-ups already pending) or the API is gone: the poll still finds it
            pass


def watch_commits(receiver: Connection, on_commit: Callable[[], None]) -> Callable[[], None]:
    """Call ``on_commit`` on the running event loop whenever a worker has committed; return a function
    that stops watching."""
    loop = asyncio.get_running_loop()
    fd = receiver.fileno()
    os.set_blocking(fd, False)

    def readable() -> None:
        try:
            if not os.read(fd, 65536):  # every sender closed: nothing will come any more
                loop.remove_reader(fd)
                return
        except BlockingIOError:
            return
        except OSError:
            log.exception("commit signal: reading the pipe failed; events are found by polling only")
            loop.remove_reader(fd)
            return
        on_commit()

    loop.add_reader(fd, readable)
    return lambda: loop.remove_reader(fd)
