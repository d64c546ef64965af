"""API latency idle and under load: ``python -m bench.load [--clients 20] [--jobs 200] [--sockets 50] [--pace S]
[--training 2] [--http httpx|aiohttp] [--api-processes N] [--postgres URL] [--followers-in-loop]
[--repeats N]``.

One ``rltrain serve`` with 2 workers on a fresh SQLite file (``--postgres URL``: on a fresh schema of that
PostgreSQL database instead). Idle: one client, nothing training, GET
/jobs/{id} and POST /jobs one after another. Loaded: ``--training`` workers (both by default) training a
long PPO job, ``--sockets`` WebSockets following those jobs (in a process of their own, bench/followers.py;
``--followers-in-loop``: in the clients' event loop, as before the twenty-second session), and
``--clients`` clients submitting ``--jobs`` jobs between them, each reading its job back 3 times after
every submission. Prints p50 / p95 / p99 per request kind and phase, measured in this process (the
clients share its one event loop, and the machine's cores with the service).

By default the load is a closed loop: each client sends its next request as soon as the last is
answered, so the API runs flat out and a request's latency is mostly its wait behind the other
clients' (about clients / throughput). ``--pace S`` makes it an open loop instead: each client starts
one round (a POST and its 3 GETs) every S seconds, at a random phase, whether or not the last round has
finished; a POST's latency counts from when its round was due, so a slow API cannot hide its backlog.

The clients run on the same cores as the service, so what they cost is taken from it: ``--http`` picks
their HTTP library, httpx (the SDK's, the default) or aiohttp (the ``bench`` extra), which spends less CPU
per request; the output says how many CPU-seconds the clients took.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import statistics
import time
from typing import Any

import httpx

from bench.common import cpu_seconds, machine
from bench.followers import Followers
from bench.latency import postgres_schema_url
from bench.service import AUTH, running_service

LONG_JOB = {"agent": "ppo", "env": "CartPole-v1", "total_timesteps": 5_000_000, "seed": 0,
            "eval": {"every_timesteps": 20_000, "episodes": 5}}
SMALL_JOB = {"agent": "q_learning", "env": "GridWorld-v0", "total_episodes": 20, "seed": 0}
#: Issue 10's targets for the loaded phase.
GET_P99_TARGET_MS, POST_P99_TARGET_MS = 50.0, 150.0


def percentiles(samples: list[float]) -> dict[str, float]:
    ordered = sorted(samples)

    def at(q: float) -> float:
        return ordered[min(len(ordered) - 1, int(q * len(ordered)))] * 1000

    return {"n": len(ordered), "p50": at(0.50), "p95": at(0.95), "p99": at(0.99),
            "mean": statistics.fmean(ordered) * 1000}


class Reply:
    """What the measurements read of a response, whichever library fetched it."""

    def __init__(self, status_code: int, headers: Any, body: bytes):
        self.status_code, self.headers, self.body = status_code, headers, body

    def json(self) -> Any:
        return json.loads(self.body)

    def raise_for_status(self) -> None:
        if self.status_code >= 400:
            raise RuntimeError(f"HTTP {self.status_code}: {self.body[:200]!r}")


class HttpxClients:
    """The clients' connections through httpx (what the SDK uses)."""

    def __init__(self, url: str, connections: int):
        self.client = httpx.AsyncClient(base_url=url, headers=AUTH, timeout=60,
                                        limits=httpx.Limits(max_connections=connections))

    async def get(self, path: str) -> Reply:
        r = await self.client.get(path)
        return Reply(r.status_code, r.headers, r.content)

    async def post(self, path: str, json: Any = None) -> Reply:
        r = await self.client.post(path, json=json)
        return Reply(r.status_code, r.headers, r.content)

    async def close(self) -> None:
        await self.client.aclose()


class AiohttpClients:
    """The clients' connections through aiohttp, which costs the shared cores less per request."""

    def __init__(self, url: str, connections: int):
        import aiohttp

        self.session = aiohttp.ClientSession(base_url=url, headers=AUTH, timeout=aiohttp.ClientTimeout(total=60),
                                             connector=aiohttp.TCPConnector(limit=connections))

    async def _request(self, method: str, path: str, body: Any = None) -> Reply:
        async with self.session.request(method, path, json=body) as r:
            return Reply(r.status, r.headers, await r.read())

    async def get(self, path: str) -> Reply:
        return await self._request("GET", path)

    async def post(self, path: str, json: Any = None) -> Reply:
        return await self._request("POST", path, json)

    async def close(self) -> None:
        await self.session.close()


CLIENTS = {"httpx": HttpxClients, "aiohttp": AiohttpClients}

SERVER_SIDE: dict[int, list[float]] = {}  # id(samples) -> the server's own time of each (Server-Timing)


async def timed(samples: list[float], request, due: float | None = None) -> Reply:
    """Await ``request``, adding its latency to ``samples``: from ``due`` (when an open loop meant to send
    it) or else from now."""
    started = time.perf_counter() if due is None else due
    response = await request
    samples.append(time.perf_counter() - started)
    response.raise_for_status()
    timing = response.headers.get("server-timing", "")
    if "dur=" in timing:
        SERVER_SIDE.setdefault(id(samples), []).append(float(timing.split("dur=")[1]) / 1000)
    return response


async def idle(client: HttpxClients | AiohttpClients, n: int) -> dict[str, list[float]]:
    gets: list[float] = []
    posts: list[float] = []
    job_id = (await client.post("/api/v1/jobs", json=SMALL_JOB)).json()["id"]
    for _ in range(n):
        await timed(gets, client.get(f"/api/v1/jobs/{job_id}"))
    for _ in range(max(n // 4, 10)):
        await timed(posts, client.post("/api/v1/jobs", json=SMALL_JOB))
        await asyncio.sleep(0.05)  # one user's pace, and the tiny jobs drain between submissions
    return {"GET /jobs/{id}": gets, "POST /jobs": posts}


async def loaded(client: HttpxClients | AiohttpClients, ws_url: str, clients: int, jobs: int,
                 sockets: int, pace: float, training: int = 2, followers_in_loop: bool = False,
                 ) -> dict[str, list[float]]:
    long_ids = [(await client.post("/api/v1/jobs", json={**LONG_JOB, "seed": i})).json()["id"]
                for i in range(training)]
    deadline = time.monotonic() + 60
    while True:
        statuses = [(await client.get(f"/api/v1/jobs/{j}")).json()["status"] for j in long_ids]
        if statuses == ["running"] * training:
            break
        assert time.monotonic() < deadline, f"the long jobs did not start: {statuses}"
        await asyncio.sleep(0.2)
    job_ids = [long_ids[i % training] for i in range(sockets if training else 0)]
    followers = Followers(ws_url, job_ids, AUTH, in_clients_loop=followers_in_loop)
    await followers.start()
    await asyncio.sleep(3.0 if job_ids else 0.0)  # the sockets have replayed and follow live
    gets: list[float] = []
    posts: list[float] = []
    per_client = jobs // clients

    async def round_(due: float | None = None) -> None:
        job_id = (await timed(posts, client.post("/api/v1/jobs", json=SMALL_JOB), due)).json()["id"]
        for _ in range(3):
            await timed(gets, client.get(f"/api/v1/jobs/{job_id}"))

    async def closed_loop_user() -> None:
        for _ in range(per_client):
            await round_()

    async def open_loop_user(phase: float) -> None:
        start = time.perf_counter() + phase
        rounds = []
        for i in range(per_client):
            due = start + i * pace
            await asyncio.sleep(max(0.0, due - time.perf_counter()))
            rounds.append(asyncio.create_task(round_(due)))
        await asyncio.gather(*rounds)

    rng = random.Random(0)
    await asyncio.gather(*(open_loop_user(rng.uniform(0, pace)) if pace else closed_loop_user()
                           for _ in range(clients)))
    received = await followers.stop()
    for job_id in long_ids:
        await client.post(f"/api/v1/jobs/{job_id}/cancel")
    where = "in the clients' event loop" if followers_in_loop else "in a process of their own"
    print(f"(the {len(job_ids)} sockets, {where}, received {received:,} events meanwhile; "
          f"their CPU seconds {followers.cpu_seconds:.1f})")
    return {"GET /jobs/{id}": gets, "POST /jobs": posts}


async def measure(url: str, args: argparse.Namespace, pids: dict[str, list[int]]) -> dict[str, dict[str, list[float]]]:
    client = CLIENTS[args.http](url, args.clients + 5)
    try:
        quiet = await idle(client, 200)
        before = {name: sum(cpu_seconds(p) for p in group) for name, group in pids.items()}
        own, wall = time.process_time(), time.perf_counter()
        busy = await loaded(client, url.replace("http://", "ws://"), args.clients, args.jobs, args.sockets, args.pace,
                            args.training, args.followers_in_loop)
        wall = time.perf_counter() - wall
        used = {name: sum(cpu_seconds(p) for p in group) - before[name] for name, group in pids.items()}
        used["clients (this process)"] = time.process_time() - own
        print(f"loaded phase: {wall:.1f} s; CPU seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in used.items()))
        return {"idle": quiet, "loaded": busy}
    finally:
        await client.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", type=int, default=20)
    parser.add_argument("--jobs", type=int, default=200)
    parser.add_argument("--sockets", type=int, default=50)
    parser.add_argument("--pace", type=float, default=0.0,
                        help="seconds between one client's rounds (an open loop); 0: a closed loop (the default)")
    parser.add_argument("--training", type=int, default=2, choices=(0, 1, 2),
                        help="long PPO jobs the 2 workers train meanwhile (0: none, and no sockets either)")
    parser.add_argument("--http", choices=sorted(CLIENTS), default="httpx",
                        help="the clients' HTTP library (their CPU comes out of the service's 2 cores)")
    parser.add_argument("--followers-in-loop", action="store_true",
                        help="follow the sockets in the HTTP clients' own event loop (before the twenty-second "
                             "session, the only way), not in a process of their own")
    parser.add_argument("--api-processes", type=int, default=1,
                        help="processes serve answers requests in (RLTRAIN_API_PROCESSES)")
    parser.add_argument("--postgres", default="",
                        help="a PostgreSQL database URL to make a fresh schema in and serve from (default: SQLite)")
    parser.add_argument("--repeats", type=int, default=1,
                        help="runs, each on a fresh service; with more than one, how many met issue 10's targets")
    args = parser.parse_args()
    loaded: list[tuple[float, float]] = []  # each run's loaded GET p99 and POST p99
    for repeat in range(args.repeats):
        if args.repeats > 1:
            print(f"run {repeat + 1} of {args.repeats}")
        results = one_run(args)
        print_results(args, results)
        loaded.append((percentiles(results["loaded"]["GET /jobs/{id}"])["p99"],
                       percentiles(results["loaded"]["POST /jobs"])["p99"]))
    if args.repeats > 1:
        gets, posts = [g for g, _ in loaded], [p for _, p in loaded]
        print(f"loaded GET p99 per run {[round(g, 1) for g in gets]} ms: <= {GET_P99_TARGET_MS:g} in "
              f"{sum(g <= GET_P99_TARGET_MS for g in gets)} of {args.repeats}; POST p99 {[round(p, 1) for p in posts]} "
              f"ms: <= {POST_P99_TARGET_MS:g} in {sum(p <= POST_P99_TARGET_MS for p in posts)}; both in "
              f"{sum(g <= GET_P99_TARGET_MS and p <= POST_P99_TARGET_MS for g, p in loaded)} of {args.repeats} "
              f"(issue 10's targets)")


def one_run(args: argparse.Namespace) -> dict[str, dict[str, list[float]]]:
    """One fresh service (SQLite, or a fresh schema of ``--postgres``), measured idle and loaded."""
    database_url, drop = postgres_schema_url(args.postgres) if args.postgres else (None, None)
    env = {"RLTRAIN_MAX_ACTIVE_JOBS_PER_USER": "10000", "RLTRAIN_MAX_SUBMISSIONS_PER_MINUTE": "100000",
           "RLTRAIN_API_PROCESSES": str(args.api_processes)}
    try:
        # A worker with no long job trains small ones.
        with running_service(workers=2, extra_env=env, database_url=database_url) as service:
            pids = {"api": service.api_pids, "workers": service.worker_pids}
            return asyncio.run(measure(service.url, args, pids))
    finally:
        if drop is not None:
            drop()


def print_results(args: argparse.Namespace, results: dict[str, dict[str, list[float]]]) -> None:
    load = "as fast as answered (closed loop)"
    if args.pace:
        offered = args.clients * 4 / args.pace
        load = f"each starting a round every {args.pace:g} s (open loop, {offered:.0f} requests/s offered)"
    print(f"API latency, ms, on {machine()}: 1 client idle; then {args.clients} clients submitting {args.jobs} jobs "
          f"(each read back 3 times) {load}, {args.sockets if args.training else 0} sockets following, "
          f"{args.training} of 2 workers training a long job; clients on {args.http}; "
          f"database {'PostgreSQL' if args.postgres else 'SQLite'}, {args.api_processes} API process(es)")
    print("| phase | request | n | p50 | p95 | p99 | mean | server p50 | server p99 |")
    print("|---|---|---|---|---|---|---|---|---|")
    for phase, kinds in results.items():
        for kind, samples in kinds.items():
            p = percentiles(samples)
            server = percentiles(SERVER_SIDE.get(id(samples), [0.0]))
            print(f"| {phase} | {kind} | {p['n']} | {p['p50']:.1f} | {p['p95']:.1f} | {p['p99']:.1f} "
                  f"| {p['mean']:.1f} | {server['p50']:.1f} | {server['p99']:.1f} |")

if __name__ == "__main__":
    main()
