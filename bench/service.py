"""The same PPO job through a running service (submit -> solved, 10 WebSocket subscribers attached)
against the same training in-process."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time

import httpx
from websockets.sync.client import connect

from bench.agents import EVAL_EPISODES, EVAL_EVERY, ours

SUBSCRIBERS = 10
KEY = "rlt_bench-operator-key"
AUTH = {"Authorization": f"Bearer {KEY}"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def through_service(seed: int, budget: int = 100_000) -> tuple[float, int]:
    """Seconds from submit to the terminal status event, and how many events each subscriber saw."""
    data_dir = tempfile.mkdtemp(prefix="rltrain-bench-")
    port = _free_port()
    env = {**os.environ, "RLTRAIN_DATA_DIR": data_dir, "RLTRAIN_POLL_INTERVAL": "0.05", "RLTRAIN_API_KEY": KEY}
    env.pop("RLTRAIN_DATABASE_URL", None)
    proc = subprocess.Popen([sys.executable, "-m", "rltrain.cli", "serve", "--port", str(port), "--workers", "1"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(f"{url}/healthz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                if time.monotonic() > deadline:
                    raise
            time.sleep(0.1)
        time.sleep(3.0)  # let the worker process finish importing before the clock starts
        counts = [0] * SUBSCRIBERS
        spec = {"agent": "ppo", "env": "CartPole-v1", "total_timesteps": budget, "seed": seed,
                "eval": {"every_timesteps": EVAL_EVERY, "episodes": EVAL_EPISODES}, "stop_on_eval_return": 475.0}
        started = time.perf_counter()
        response = httpx.post(f"{url}/api/v1/jobs", json=spec, headers=AUTH)
        response.raise_for_status()
        job_id = response.json()["id"]

        def subscribe(i: int) -> None:
            with connect(f"ws://127.0.0.1:{port}/api/v1/jobs/{job_id}/events?after=0", additional_headers=AUTH) as ws:
                for message in ws:
                    counts[i] += 1
                    json.loads(message)

        threads = [threading.Thread(target=subscribe, args=(i,)) for i in range(SUBSCRIBERS)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(600)
        elapsed = time.perf_counter() - started
        return elapsed, min(counts)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)


def in_process(seed: int, budget: int = 100_000) -> float:
    started = time.perf_counter()
    ours("ppo", seed, budget)
    return time.perf_counter() - started
