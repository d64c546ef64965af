"""The API's own CPU time per request: ``python -m bench.api_cpu [--requests 600] [--clients 10]``.

One ``rltrain serve --workers 1`` on a fresh SQLite file; ``--clients`` httpx clients (one event loop in
this process) send ``--requests`` GET /jobs/{id} between them, then as many POST /jobs of a tiny
GridWorld job. Prints the API process's CPU seconds per request (from /proc), which does not depend on
how fast the clients are. POSTs include what the API spends on the jobs the worker then trains (their
events); GETs are the cleaner figure. Compare code versions by alternating runs on one machine.
"""

from __future__ import annotations

import argparse
import asyncio
import time

import httpx

from bench.common import cpu_seconds, machine
from bench.load import SMALL_JOB
from bench.service import AUTH, running_service


async def measure(url: str, api_pid: int, requests: int, clients: int) -> dict[str, tuple[float, float]]:
    out = {}
    async with httpx.AsyncClient(base_url=url, headers=AUTH, timeout=60) as client:
        job_id = (await client.post("/api/v1/jobs", json=SMALL_JOB)).json()["id"]
        for _ in range(50):  # warm
            await client.get(f"/api/v1/jobs/{job_id}")
        for kind in ("GET", "POST"):
            cpu, wall = cpu_seconds(api_pid), time.perf_counter()

            async def user(kind: str = kind) -> None:
                for _ in range(requests // clients):
                    if kind == "GET":
                        (await client.get(f"/api/v1/jobs/{job_id}")).raise_for_status()
                    else:
                        (await client.post("/api/v1/jobs", json=SMALL_JOB)).raise_for_status()

            await asyncio.gather(*(user() for _ in range(clients)))
            out[kind] = ((cpu_seconds(api_pid) - cpu) / requests * 1000, time.perf_counter() - wall)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--requests", type=int, default=600)
    parser.add_argument("--clients", type=int, default=10)
    args = parser.parse_args()
    env = {"RLTRAIN_MAX_ACTIVE_JOBS_PER_USER": "100000", "RLTRAIN_MAX_SUBMISSIONS_PER_MINUTE": "100000"}
    with running_service(workers=1, extra_env=env) as service:
        results = asyncio.run(measure(service.url, service.api_pid, args.requests, args.clients))
    print(f"API CPU per request on {machine()}, {args.clients} clients, {args.requests} requests each kind:")
    for kind, (ms, wall) in results.items():
        print(f"  {kind}: {ms:.2f} ms of API CPU per request ({wall:.1f} s wall)")


if __name__ == "__main__":
    main()
