"""How soon a job's end reaches its WebSocket subscribers, by who wrote it and where the record is.

Three set-ups, each a real ``rltrain serve`` (uvicorn) with 10 subscribers per job:

- ``sqlite, serve's worker``: ``serve --workers 1`` on SQLite (the local socket signal);
- ``sqlite, standalone worker``: ``serve --workers 0`` and a separate ``rltrain worker`` on the same file;
- ``postgres, standalone worker``: the same on PostgreSQL (``NOTIFY``/``LISTEN``), as a worker on another
  machine would run.

For each job (PPO on CartPole-v1 until solved, as bench/service.py runs it): the job's ``finished_at``
(written by the worker in the transaction that ends it) to the moment the last subscriber has read the
terminal status event. The events poll is left at the server's default (1 s here), so anything well under
a second came from the signal. Same machine, same clock. Run from another checkout's tree (``PYTHONPATH``
and its own venv), it measures that version the same way.

    python -m bench.latency --jobs 15 [--postgres postgresql+psycopg://postgres@127.0.0.1:5432/test]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import secrets
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import datetime

import httpx
from websockets.asyncio.client import connect

from bench.service import AUTH, KEY, _free_port

SUBSCRIBERS = 10
# The service benchmark's job (bench/service.py): PPO on CartPole-v1 until solved, about a second here.
JOB = {"agent": "ppo", "env": "CartPole-v1", "total_timesteps": 100_000, "seed": 0,
       "eval": {"every_timesteps": 2500, "episodes": 20}, "stop_on_eval_return": 475.0}
WARM_UP_JOB = {"agent": "q_learning", "env": "GridWorld-v0", "total_episodes": 1, "seed": 0}


def _wait_healthy(http: httpx.Client, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while True:
        try:
            if http.get("/healthz", timeout=1).status_code == 200:
                return
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline:
            raise TimeoutError("serve did not start")
        time.sleep(0.1)


@contextmanager
def running(database_url: str | None, standalone_worker: bool) -> Iterator[httpx.Client]:
    data_dir = tempfile.mkdtemp(prefix="rltrain-latency-")
    env = {**os.environ, "RLTRAIN_DATA_DIR": data_dir, "RLTRAIN_API_KEY": KEY}
    env.pop("RLTRAIN_DATABASE_URL", None)
    if database_url:
        env["RLTRAIN_DATABASE_URL"] = database_url
    port = _free_port()
    workers = "0" if standalone_worker else "1"
    procs = [subprocess.Popen([sys.executable, "-m", "rltrain.cli", "serve", "--port", str(port),
                               "--workers", workers], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)]
    http = httpx.Client(base_url=f"http://127.0.0.1:{port}", headers=AUTH)
    try:
        _wait_healthy(http)
        if standalone_worker:
            procs.append(subprocess.Popen([sys.executable, "-m", "rltrain.cli", "worker"], env=env,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        first = http.post("/api/v1/jobs", json=WARM_UP_JOB).json()["id"]
        deadline = time.monotonic() + 90
        while http.get(f"/api/v1/jobs/{first}").json()["status"] != "succeeded":
            if time.monotonic() > deadline:
                raise TimeoutError("the worker did not finish a first job")
            time.sleep(0.1)
        yield http
    finally:
        http.close()
        for proc in reversed(procs):
            proc.send_signal(signal.SIGTERM)
            proc.wait(30)


def one_job(http: httpx.Client, seed: int) -> float:
    """Seconds from the job's finished_at to the last subscriber's read of the terminal event."""
    job_id = http.post("/api/v1/jobs", json={**JOB, "seed": seed}).json()["id"]
    ws_url = str(http.base_url).replace("http://", "ws://").rstrip("/")
    received: list[float] = []

    async def subscribe() -> None:
        async with connect(f"{ws_url}/api/v1/jobs/{job_id}/events?after=0", additional_headers=AUTH) as ws:
            async for message in ws:
                event = json.loads(message)
                if event["type"] == "status" and event["data"]["status"] == "succeeded":
                    received.append(time.time())

    async def all_of_them() -> None:
        await asyncio.wait_for(asyncio.gather(*(subscribe() for _ in range(SUBSCRIBERS))), timeout=120)

    asyncio.run(all_of_them())
    finished = datetime.fromisoformat(http.get(f"/api/v1/jobs/{job_id}").json()["finished_at"]).timestamp()
    return max(received) - finished


def postgres_schema_url(base: str) -> tuple[str, Callable[[], None]]:
    from sqlalchemy import create_engine, text

    schema = f"bench_{secrets.token_hex(4)}"
    admin = create_engine(base, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE SCHEMA "{schema}"'))

    def drop() -> None:
        with admin.connect() as conn:
            conn.execute(text(f'DROP SCHEMA "{schema}" CASCADE'))
        admin.dispose()

    sep = "&" if "?" in base else "?"
    return f"{base}{sep}options=-csearch_path%3D{schema}", drop


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--jobs", type=int, default=20)
    parser.add_argument("--postgres", default="postgresql+psycopg://postgres@127.0.0.1:5432/test",
                        help="a PostgreSQL database to make a schema in; empty: skip PostgreSQL")
    args = parser.parse_args()
    setups: list[tuple[str, str | None, bool]] = [("sqlite, serve's worker", None, False),
                                                  ("sqlite, standalone worker", None, True)]
    drop = None
    if args.postgres:
        url, drop = postgres_schema_url(args.postgres)
        setups.append(("postgres, standalone worker", url, True))
    print(f"job end -> the last of {SUBSCRIBERS} subscribers has the terminal event, {args.jobs} jobs each "
          f"(PPO CartPole-v1 until solved, seeds 0-4); events poll at the server's default")
    try:
        for name, url, standalone in setups:
            with running(url, standalone) as http:
                lags = sorted(one_job(http, i % 5) * 1000 for i in range(args.jobs))
            print(f"- {name}: median {statistics.median(lags):.1f} ms, max {lags[-1]:.1f} ms "
                  f"(all: {', '.join(f'{x:.0f}' for x in lags)})", flush=True)
    finally:
        if drop is not None:
            drop()


if __name__ == "__main__":
    main()
