"""Throughput, start latency and per-job overhead of the executors, side by side in one run.

Three set-ups, each a real ``rltrain serve --workers 0`` on a fresh PostgreSQL schema (the multi-machine
record) with its claimers started beside it:

- ``local, 1 worker``: ``rltrain worker --concurrency 1``;
- ``local, 2 workers``: ``rltrain worker --concurrency 2``;
- ``ray, 2 nodes``: a local two-node Ray cluster on loopback (``ray.cluster_utils.Cluster``: a head with no
  CPUs, two nodes of one CPU each) and ``rltrain worker --executor ray``.

For each: a stream of ``--jobs`` short jobs (Q-learning on GridWorld, submitted at once) gives jobs per hour
(first submission to last finish) and submit -> running latency (``started_at - created_at``; median and
p99); then ``--repeats`` PPO CartPole-v1 jobs of ``--ppo-steps`` steps, one at a time, each timed from
submission to its end, after a first (warm-up) one: on Ray, the measured jobs reuse the warm actor the
warm-up left. The overhead is Ray's median over the local 1-worker median.

    python -m bench.scaleout [--jobs 30] [--repeats 3] [--ppo-steps 20000] [--postgres URL]
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import datetime

import httpx

from bench.common import machine
from bench.latency import _wait_healthy, postgres_schema_url
from bench.service import AUTH, KEY, _free_port

SHORT = {"agent": "q_learning", "env": "GridWorld-v0", "total_episodes": 300, "eval": {"every_timesteps": None}}
PPO = {"agent": "ppo", "env": "CartPole-v1", "eval": {"every_timesteps": None, "episodes": 5}}


def _time(value: str) -> float:
    return datetime.fromisoformat(value).timestamp()


@contextmanager
def cluster() -> Iterator[str]:
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"  # keep Ray on loopback
    from ray.cluster_utils import Cluster

    nodes = Cluster(initialize_head=True, connect=False, head_node_args={
        "num_cpus": 0, "gcs_server_port": _free_port(), "node_ip_address": "127.0.0.1", "include_dashboard": False})
    for _ in range(2):
        nodes.add_node(num_cpus=1, node_ip_address="127.0.0.1")
    try:
        yield nodes.address
    finally:
        nodes.shutdown()


@contextmanager
def service(database_url: str, claimer: list[str]) -> Iterator[httpx.Client]:
    data_dir = tempfile.mkdtemp(prefix="rltrain-scaleout-")
    env = {**os.environ, "RLTRAIN_DATA_DIR": data_dir, "RLTRAIN_API_KEY": KEY, "RLTRAIN_DATABASE_URL": database_url,
           "RLTRAIN_MAX_SUBMISSIONS_PER_MINUTE": "10000", "RLTRAIN_MAX_ACTIVE_JOBS_PER_USER": "10000"}
    port = _free_port()
    procs = [subprocess.Popen([sys.executable, "-m", "rltrain.cli", "serve", "--port", str(port), "--workers", "0"],
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    http = httpx.Client(base_url=f"http://127.0.0.1:{port}", headers=AUTH, timeout=30)
    try:
        _wait_healthy(http)
        procs.append(subprocess.Popen([sys.executable, "-m", "rltrain.cli", "worker", *claimer], env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        yield http
    finally:
        http.close()
        for proc in reversed(procs):
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(40)
            except subprocess.TimeoutExpired:
                proc.kill()


def wait_done(http: httpx.Client, ids: list[str], timeout: float = 900) -> list[dict]:
    deadline = time.monotonic() + timeout
    done: dict[str, dict] = {}
    while len(done) < len(ids):
        for job_id in ids:
            if job_id not in done:
                job = http.get(f"/api/v1/jobs/{job_id}").json()
                if job["status"] in ("succeeded", "failed", "cancelled"):
                    assert job["status"] == "succeeded", job
                    done[job_id] = job
        if time.monotonic() > deadline:
            raise TimeoutError(f"{len(ids) - len(done)} jobs did not finish")
        time.sleep(0.2)
    return [done[job_id] for job_id in ids]


def stream(http: httpx.Client, n: int) -> dict[str, float]:
    ids = [http.post("/api/v1/jobs", json={**SHORT, "seed": i}).json()["id"] for i in range(n)]
    jobs = wait_done(http, ids)
    first = min(_time(j["created_at"]) for j in jobs)
    last = max(_time(j["finished_at"]) for j in jobs)
    waits = sorted(_time(j["started_at"]) - _time(j["created_at"]) for j in jobs)
    return {"jobs_per_hour": n / (last - first) * 3600, "start_p50": statistics.median(waits),
            "start_p99": waits[min(len(waits) - 1, int(0.99 * len(waits)))]}


def ppo_job(http: httpx.Client, steps: int, seed: int) -> float:
    job_id = http.post("/api/v1/jobs", json={**PPO, "total_timesteps": steps, "seed": seed}).json()["id"]
    job = wait_done(http, [job_id])[0]
    return _time(job["finished_at"]) - _time(job["created_at"])


def measure(http: httpx.Client, jobs: int, repeats: int, steps: int) -> dict[str, float]:
    ppo_job(http, steps, seed=100)  # warm-up: imports, and on Ray an actor left warm for the next job
    times = [ppo_job(http, steps, seed=i) for i in range(repeats)]
    return {**stream(http, jobs), "ppo_seconds": statistics.median(times)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--jobs", type=int, default=30)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--ppo-steps", type=int, default=20_000)
    parser.add_argument("--postgres", default="postgresql+psycopg://postgres@127.0.0.1:5432/test")
    args = parser.parse_args()
    print(f"# machine: {machine()}")
    print(f"# {args.jobs} Q-learning GridWorld jobs (300 episodes) at once; PPO CartPole-v1 {args.ppo_steps} steps "
          f"x {args.repeats} one at a time, after one warm-up; all on PostgreSQL")
    results: dict[str, dict[str, float]] = {}
    for name, claimer in (("local, 1 worker", ["--concurrency", "1"]), ("local, 2 workers", ["--concurrency", "2"]),
                          ("ray, 2 nodes", None)):
        url, drop = postgres_schema_url(args.postgres)
        try:
            if claimer is None:
                with cluster() as address, service(url, ["--executor", "ray", "--ray-address", address]) as http:
                    results[name] = measure(http, args.jobs, args.repeats, args.ppo_steps)
            else:
                with service(url, claimer) as http:
                    results[name] = measure(http, args.jobs, args.repeats, args.ppo_steps)
        finally:
            drop()
        r = results[name]
        print(f"{name:18s} {r['jobs_per_hour']:8.0f} jobs/h   submit->running p50 {r['start_p50'] * 1000:7.0f} ms "
              f"p99 {r['start_p99'] * 1000:7.0f} ms   PPO job {r['ppo_seconds']:6.2f} s", flush=True)
    local, ray = results["local, 1 worker"]["ppo_seconds"], results["ray, 2 nodes"]["ppo_seconds"]
    print(f"PPO job through the Ray executor (warm actor) / local worker: {ray / local:.3f} "
          f"({(ray / local - 1) * 100:+.1f} %; target at most +10 %)")


if __name__ == "__main__":
    main()
