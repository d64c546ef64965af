"""The same PPO job through a running service (submit -> solved, 10 WebSocket subscribers attached)
against the same training in-process."""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import httpx
from websockets.asyncio.client import connect

from bench.agents import EVAL_EPISODES, EVAL_EVERY, ours
from bench.common import cpu_seconds
from rltrain_service.jobs.status import JobStatus

SUBSCRIBERS = 10
KEY = "rlt_bench-operator-key-at-least-32-characters"
AUTH = {"Authorization": f"Bearer {KEY}"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(c) for c in f.read().split()]
    except OSError:
        return []


def _nice(pid: int) -> int:
    """A process's nice value (Linux /proc); 0 when it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return int(f.read().rsplit(")", 1)[1].split()[16])
    except OSError:
        return 0


@dataclass
class RunningService:
    url: str
    api_pid: int
    worker_pids: list[int]  # serve's children at a lowered priority: its workers
    extra_api_pids: list[int]  # the rest: its extra API processes (RLTRAIN_API_PROCESSES), multiprocessing's helper

    @property
    def api_pids(self) -> list[int]:
        return [self.api_pid, *self.extra_api_pids]
    # One client kept open, as the SDK does: building one costs ~25 ms (its TLS context), which would
    # land on the service's clock.
    http: httpx.Client


@contextmanager
def running_service(workers: int = 1, extra_env: dict[str, str] | None = None,
                    database_url: str | None = None) -> Iterator[RunningService]:
    """``rltrain serve`` on a fresh SQLite file (or ``database_url``, which should be empty) and a free port,
    with its worker warm. Its data dir is removed afterwards, unless ``RLTRAIN_BENCH_KEEP_DATA`` is set
    (then its path is printed: its database says what each job did)."""
    data_dir = tempfile.mkdtemp(prefix="rltrain-bench-")
    port = _free_port()
    env = {**os.environ, "RLTRAIN_DATA_DIR": data_dir, "RLTRAIN_API_KEY": KEY, **(extra_env or {})}
    env.pop("RLTRAIN_DATABASE_URL", None)
    if database_url:
        env["RLTRAIN_DATABASE_URL"] = database_url
    proc = subprocess.Popen([sys.executable, "-m", "rltrain.cli", "serve", "--port", str(port), "--workers",
                             str(workers)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    http = httpx.Client(base_url=url, headers=AUTH)
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if http.get("/healthz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                if time.monotonic() > deadline:
                    raise
            time.sleep(0.1)
        # A one-episode job first, so measurements start once the worker has started up and claimed work.
        first = http.post("/api/v1/jobs", json={
            "agent": "q_learning", "env": "GridWorld-v0", "total_episodes": 1, "seed": 0}).json()["id"]
        while http.get(f"/api/v1/jobs/{first}").json()["status"] != "succeeded":
            if time.monotonic() > deadline:
                raise TimeoutError("the worker did not finish the warm-up job within 60 s")
            time.sleep(0.1)
        children = _children(proc.pid)
        yield RunningService(url, proc.pid, [c for c in children if _nice(c) > 0],
                             [c for c in children if _nice(c) <= 0], http)
    finally:
        http.close()
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
        if os.environ.get("RLTRAIN_BENCH_KEEP_DATA"):
            print(f"the service's data dir is kept: {data_dir}", file=sys.stderr)
        else:
            shutil.rmtree(data_dir, ignore_errors=True)


def through_service(service: RunningService, seed: int,
                    budget: int = 100_000) -> tuple[float, int, dict[str, float]]:
    """Seconds from submit until the last subscriber has read the terminal status event, how many events
    each saw, and the CPU seconds the API process, the worker and this process's subscribers spent meanwhile."""
    processes = {"api": [service.api_pid], "workers": service.worker_pids}
    ws_url = service.url.replace("http://", "ws://")
    counts = [0] * SUBSCRIBERS
    received: list[float | None] = [None] * SUBSCRIBERS  # when each subscriber read the terminal status event
    cpu_before = {name: sum(cpu_seconds(p) for p in pids) for name, pids in processes.items()}
    own_before = time.process_time()
    spec = {"agent": "ppo", "env": "CartPole-v1", "total_timesteps": budget, "seed": seed,
            "eval": {"every_timesteps": EVAL_EVERY, "episodes": EVAL_EPISODES}, "stop_on_eval_return": 475.0}
    started = time.perf_counter()
    response = service.http.post("/api/v1/jobs", json=spec)
    response.raise_for_status()
    job_id = response.json()["id"]

    async def subscribe(i: int) -> None:
        async with connect(f"{ws_url}/api/v1/jobs/{job_id}/events?after=0", additional_headers=AUTH) as ws:
            async for message in ws:
                counts[i] += 1
                event = json.loads(message)
                if event["type"] == "status" and JobStatus(event["data"]["status"]).is_terminal():
                    received[i] = time.perf_counter()

    async def subscribe_all() -> None:
        await asyncio.wait_for(asyncio.gather(*(subscribe(i) for i in range(SUBSCRIBERS))), timeout=600)

    # All subscribers on one event loop: the users they stand for run elsewhere, so on this 2-core machine
    # they should take as little CPU from the service as a client can (ten threads of the sync client
    # took 0.055 CPU seconds per job here, one loop 0.042).
    asyncio.run(subscribe_all())
    # The user knows the job is solved once the terminal event has arrived; the close handshake that
    # follows is not part of it.
    if None in received:
        raise RuntimeError(f"job {job_id}: a subscriber never read the terminal status event")
    elapsed = max(received) - started
    cpu = {name: sum(cpu_seconds(p) for p in pids) - cpu_before[name] for name, pids in processes.items()}
    cpu["subscribers"] = time.process_time() - own_before
    return elapsed, min(counts) if counts else 0, cpu


def in_process(seed: int, budget: int = 100_000) -> tuple[float, float]:
    """Wall seconds and CPU seconds of the same job trained in this process."""
    started, cpu = time.perf_counter(), time.process_time()
    ours("ppo", seed, budget)
    return time.perf_counter() - started, time.process_time() - cpu
