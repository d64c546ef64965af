"""WebSockets following jobs' events for the load benchmark (bench/load.py): in a process of their own or
as tasks of the caller's event loop. This module imports only what a follower needs, so that the process
starts in a fraction of a second (bench.service imports torch)."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from typing import Any

from websockets.asyncio.client import connect

from bench.common import cpu_seconds


async def _follow_all(ws_url: str, job_ids: list[str], headers: dict[str, str], received: list[int]) -> None:
    async def follow(job_id: str) -> None:
        # Iterating the socket, not ``wait_for(ws.recv(), ...)`` per message: that made a task and a timer
        # for every event (docs/benchmarks.md, twenty-first session).
        async with connect(f"{ws_url}/api/v1/jobs/{job_id}/events?after=0", additional_headers=headers,
                           close_timeout=0.5) as ws:
            async for _ in ws:
                received[0] += 1

    tasks = [asyncio.create_task(follow(job_id)) for job_id in job_ids]
    try:
        await asyncio.gather(*tasks)
    finally:
        for task in tasks:
            task.cancel()  # each closes its socket on the way out
        for outcome in await asyncio.gather(*tasks, return_exceptions=True):
            if not isinstance(outcome, asyncio.CancelledError | None):
                raise outcome  # a socket that failed, not one the phase's end stopped


async def _follow_until_stdin_closes(ws_url: str, job_ids: list[str], headers: dict[str, str]) -> int:
    received = [0]
    follow = asyncio.create_task(_follow_all(ws_url, job_ids, headers, received))
    stdin_closed = asyncio.create_task(asyncio.to_thread(sys.stdin.read))
    await asyncio.wait([follow, stdin_closed], return_when=asyncio.FIRST_COMPLETED)
    follow.cancel()
    try:
        await follow  # raises what a failed follower raised
    except asyncio.CancelledError:
        pass
    return received[0]


def main() -> None:
    """``python -m bench.followers WS_URL HEADERS_JSON JOB_ID...``: follow until stdin closes, then print
    how many events arrived."""
    ws_url, headers, job_ids = sys.argv[1], json.loads(sys.argv[2]), sys.argv[3:]
    print(asyncio.run(_follow_until_stdin_closes(ws_url, job_ids, headers)), flush=True)


class Followers:
    """``len(job_ids)`` WebSockets following those jobs' events from the first: in a process of their own
    (``python -m bench.followers``), as real followers are other programs, or as tasks of the HTTP clients'
    own event loop (``in_clients_loop``), where each burst of events (a worker's flush is 1,500-3,000
    messages to 50 sockets within about 100 ms) kept the clients from reading their responses and counted
    in the requests' latency (docs/benchmarks.md, twenty-second session). ``cpu_seconds``: the process's,
    its start and the sockets' replay of the jobs' history included."""

    def __init__(self, ws_url: str, job_ids: list[str], headers: dict[str, str], in_clients_loop: bool):
        self.ws_url, self.job_ids, self.headers, self.in_clients_loop = ws_url, job_ids, headers, in_clients_loop
        self.cpu_seconds = 0.0
        self._received = [0]
        self._task: asyncio.Task[None] | None = None
        self._process: Any = None

    async def start(self) -> None:
        if not self.job_ids:
            return
        if self.in_clients_loop:
            self._task = asyncio.create_task(_follow_all(self.ws_url, self.job_ids, self.headers, self._received))
            return
        self._process = subprocess.Popen(
            [sys.executable, "-m", "bench.followers", self.ws_url, json.dumps(self.headers), *self.job_ids],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    async def stop(self) -> int:
        """Stop following; the number of events received. A follower that failed raises here."""
        if self._task is not None:
            if self._task.done():
                self._task.result()  # raises what the follower raised
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            return self._received[0]
        if self._process is None:
            return 0
        if self._process.poll() is not None:
            raise RuntimeError(f"the followers' process ended early (exit code {self._process.returncode})")
        self.cpu_seconds = cpu_seconds(self._process.pid)
        output, _ = await asyncio.to_thread(self._process.communicate, None, 10)
        if self._process.returncode != 0:
            raise RuntimeError(f"the followers' process failed (exit code {self._process.returncode})")
        return int(output)


if __name__ == "__main__":
    main()
