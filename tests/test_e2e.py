"""End to end: a real ``rltrain serve`` subprocess (uvicorn, SQLite file, 2 worker processes),
driven over HTTP, WebSocket, the SDK and the CLI."""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from websockets.sync.client import connect

from rltrain import AsyncClient, BadRequest, Client, NotFound
from rltrain_service.envs.gridworld import GridWorldEnv
from tests.serving import AUTH, OPERATOR_KEY, REPO, start_server

pytestmark = pytest.mark.timeout(240)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    running = start_server(tmp_path_factory.mktemp("serve"), workers=2, RLTRAIN_WARM_UP="true")  # as users run it
    yield {"url": running.url, "port": running.port, "data_dir": running.data_dir, "proc": running.proc}
    running.stop()


@pytest.fixture
def client(server):
    with Client(server["url"], api_key=OPERATOR_KEY) as c:
        yield c


def ws_url(server, job_id, after):
    return f"ws://127.0.0.1:{server['port']}/api/v1/jobs/{job_id}/events?after={after}"


def test_http_submit_and_websocket_replay_across_a_dropped_connection(server):
    spec = {"agent": "q_learning", "env": "CartPole-v1", "total_timesteps": 5_000_000, "seed": 3,
            "eval": {"every_timesteps": 20_000, "episodes": 3}}
    response = httpx.post(f"{server['url']}/api/v1/jobs", json=spec, headers=AUTH)
    assert response.status_code == 201
    job_id = response.json()["id"]

    first: list[dict] = []
    with connect(ws_url(server, job_id, 0), additional_headers=AUTH) as ws:
        while len(first) < 40:
            first.append(json.loads(ws.recv(timeout=60)))
    # The socket was dropped while the job runs; pick up from the last seq seen.
    assert httpx.get(f"{server['url']}/api/v1/jobs/{job_id}", headers=AUTH).json()["status"] in ("queued", "running")
    rest: list[dict] = []
    with connect(ws_url(server, job_id, first[-1]["seq"]), additional_headers=AUTH) as ws:
        for message in ws:
            rest.append(json.loads(message))
            if len(rest) == 300:  # enough live events: end the job so the stream closes
                assert httpx.post(f"{server['url']}/api/v1/jobs/{job_id}/cancel", headers=AUTH).status_code == 202
        assert ws.close_code == 1000
    events = first + rest
    seqs = [e["seq"] for e in events]
    assert seqs == list(range(1, len(events) + 1))  # no gap, no duplicate
    assert events[0]["type"] == "status" and events[0]["data"]["status"] == "queued"
    assert events[1]["type"] == "status" and events[1]["data"]["status"] == "running"
    assert events[-1]["type"] == "status" and events[-1]["data"]["status"] == "cancelled"
    assert {e["type"] for e in events} >= {"status", "metric", "checkpoint"}
    assert all(e["job_id"] == job_id for e in events)
    metric = next(e for e in events if e["type"] == "metric")
    assert metric["data"]["seq"] == metric["seq"] and metric["data"]["kind"] in ("episode", "train", "eval")

    # a full replay of the finished job is the same stream
    with connect(ws_url(server, job_id, 0), additional_headers=AUTH) as ws:
        replay = [json.loads(m) for m in ws]
    assert [e["seq"] for e in replay] == seqs


def test_sdk_submit_events_wait_metrics_download_load_policy_act(server, client, tmp_path):
    job = client.submit(agent="q_learning", env="GridWorld-v0", total_episodes=1000, seed=0,
                        eval={"every_timesteps": 2000, "episodes": 5})
    events = list(client.events(job.id))
    assert events[-1].is_terminal and events[-1].data["status"] == "succeeded"
    done = client.wait(job.id, timeout=60)
    assert done.status == "succeeded" and done.progress.episodes == 1000
    metrics = client.metrics(job.id)
    assert len([m for m in metrics if m.kind == "episode"]) == 1000
    path = tmp_path / "model.safetensors"
    payload = client.download_checkpoint(job.id, "best", path)
    assert path.read_bytes() == payload
    policy = client.load_policy(job.id)
    env = GridWorldEnv()
    obs, _ = env.reset()
    for steps in range(1, 30):  # noqa: B007  (steps is read after the loop)
        obs, _, terminated, _, _ = env.step(policy.act(obs))
        if terminated:
            break
    assert terminated and steps == 6
    assert client.predict(job.id, [0, 1, 2]) == policy.act_batch([0, 1, 2])
    with pytest.raises(NotFound):
        list(client.events("job_doesnotexist"))


def test_async_client_follows_events(server):
    async def main():
        async with AsyncClient(server["url"], api_key=OPERATOR_KEY) as client:
            job = await client.submit(agent="q_learning", env="GridWorld-v0", total_episodes=200, seed=1)
            seqs = [event.seq async for event in client.events(job.id)]
            finished = await client.wait(job.id, timeout=60)
            return seqs, finished

    seqs, finished = asyncio.run(main())
    assert finished.status == "succeeded"
    assert seqs == list(range(1, len(seqs) + 1))


def test_two_jobs_train_at_the_same_time_on_two_workers(client):
    jobs = [client.submit(agent="q_learning", env="CartPole-v1", total_timesteps=100_000, seed=s,
                          eval={"every_timesteps": None, "episodes": 1}) for s in (10, 11)]
    a, b = (client.wait(j.id, timeout=180) for j in jobs)
    assert a.status == b.status == "succeeded"
    assert a.started_at < b.finished_at and b.started_at < a.finished_at  # they overlapped


def test_cancel_takes_effect_within_two_seconds(client):
    job = client.submit(agent="dqn", env="CartPole-v1", total_timesteps=1_000_000, seed=0)
    deadline = time.monotonic() + 60
    while client.get(job.id).progress.timesteps < 500:
        assert time.monotonic() < deadline
        time.sleep(0.1)
    start = time.monotonic()
    assert client.cancel(job.id).status == "running"  # accepted; the worker stops cooperatively
    while client.get(job.id).status != "cancelled":
        assert time.monotonic() - start < 2.0, "cancel took longer than two seconds"
        time.sleep(0.05)
    assert client.get(job.id).finished_at is not None


def test_failing_job_ends_failed_and_the_worker_carries_on(client):
    bad = client.submit(agent="faulty", env="GridWorld-v0", total_episodes=10, hyperparameters={"fail_after_steps": 5})
    failed = client.wait(bad.id, timeout=60)
    assert failed.status == "failed"
    assert failed.error.code == "training_error" and "deliberate failure after 5 steps" in failed.error.message
    goods = [client.submit(agent="q_learning", env="GridWorld-v0", total_episodes=100, seed=s) for s in range(3)]
    assert [client.wait(g.id, timeout=60).status for g in goods] == ["succeeded"] * 3


def run_cli(server, *args, timeout=120, env=None):
    env = {**os.environ, "RLTRAIN_API_URL": server["url"], "RLTRAIN_API_KEY": OPERATOR_KEY, "COLUMNS": "200",
           **(env or {})}
    return subprocess.run([sys.executable, "-m", "rltrain.cli", *args], env=env, capture_output=True, text=True,
                          timeout=timeout)


def test_cli_submit_follow_status_list_cancel_download(server, tmp_path):
    result = run_cli(server, "submit", "q_learning", "GridWorld-v0", "--episodes", "400", "--seed", "0",
                     "--set", "learning_rate=0.2", "--eval-every", "1000", "--follow")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "succeeded" in result.stdout and "eval at" in result.stdout
    job_id = result.stdout.split("submitted ")[1].split()[0]

    status = run_cli(server, "status", job_id, "--json")
    assert status.returncode == 0 and json.loads(status.stdout)["hyperparameters"]["learning_rate"] == 0.2
    listing = run_cli(server, "list", "--agent", "q_learning")
    assert job_id in listing.stdout
    cancel = run_cli(server, "cancel", job_id)
    assert cancel.returncode == 2 and "409" in cancel.stderr  # already finished
    out = tmp_path / "policy.safetensors"
    download = run_cli(server, "download", job_id, "-o", str(out))
    assert download.returncode == 0 and out.stat().st_size > 0
    bad = run_cli(server, "submit", "dqm", "CartPole-v1", "--timesteps", "10")
    assert bad.returncode == 2 and "did you mean 'dqn'" in bad.stderr


def test_many_idle_subscribers_do_not_hold_a_job_back(server, client):
    job = client.submit(agent="q_learning", env="CartPole-v1", total_timesteps=60_000, seed=5,
                        eval={"every_timesteps": 20_000, "episodes": 2})
    # opened, and never read while the job trains
    sockets = [connect(ws_url(server, job.id, 0), additional_headers=AUTH) for _ in range(10)]
    try:
        done = client.wait(job.id, timeout=120)
        assert done.status == "succeeded"
        for ws in sockets:
            seqs = [json.loads(m)["seq"] for m in ws]  # each still gets the whole stream, then a close
            assert seqs == list(range(1, len(seqs) + 1)) and ws.close_code == 1000
    finally:
        for ws in sockets:
            ws.close()


def run_a_first_job(client: Client) -> None:
    """One tiny job to the end: the worker has started up and is idle, so what a test times next is
    the service's own latency."""
    warm = client.wait(client.submit(agent="q_learning", env="GridWorld-v0", total_episodes=1, seed=0).id,
                       timeout=90)
    assert warm.status == "succeeded"


def test_serve_wakes_its_worker_when_a_job_is_queued(tmp_path):
    # Polling alone would leave the job queued for up to a minute; serve's wake-up starts it at once.
    running = start_server(tmp_path, workers=1, RLTRAIN_POLL_INTERVAL="60")
    try:
        with Client(running.url, api_key=OPERATOR_KEY) as c:
            run_a_first_job(c)
            time.sleep(0.5)  # the worker is in its minute-long sleep
            started = time.monotonic()
            job = c.wait(c.submit(agent="q_learning", env="GridWorld-v0", total_episodes=5, seed=1).id, timeout=30)
            assert job.status == "succeeded"
            assert time.monotonic() - started < 5.0
    finally:
        running.stop()


def test_serve_streams_a_local_workers_events_without_waiting_for_its_poll(tmp_path):
    # With a 30 s events poll, only the workers' commit signal can deliver these within seconds.
    running = start_server(tmp_path, workers=1, RLTRAIN_EVENTS_POLL_INTERVAL="30")
    try:
        with Client(running.url, api_key=OPERATOR_KEY) as c:
            run_a_first_job(c)
            job = c.submit(agent="q_learning", env="GridWorld-v0", total_episodes=20, seed=0)
            url = f"ws://127.0.0.1:{running.port}/api/v1/jobs/{job.id}/events?after=0"
            started = time.monotonic()
            with connect(url, additional_headers=AUTH) as ws:
                # Events are sent uncompressed unless RLTRAIN_WS_COMPRESSION asks for permessage-deflate.
                assert "permessage-deflate" not in (ws.response.headers.get("Sec-WebSocket-Extensions") or "")
                events = [json.loads(m) for m in ws]
            assert events[-1]["type"] == "status" and events[-1]["data"]["status"] == "succeeded"
            assert time.monotonic() - started < 10
    finally:
        running.stop()


def test_sdk_events_after_the_end_of_a_finished_job_return_at_once(server, client):
    job = client.wait(client.submit(agent="q_learning", env="GridWorld-v0", total_episodes=5, seed=2).id, timeout=60)
    last = client.stored_events(job.id)[-1].seq
    started = time.monotonic()
    assert list(client.events(job.id, after=last)) == []
    assert time.monotonic() - started < 5

    async def follow_async() -> list:
        async with AsyncClient(server["url"], api_key=OPERATOR_KEY) as c:
            return [e async for e in c.events(job.id, after=last)]

    assert asyncio.run(follow_async()) == []
    with pytest.raises(BadRequest) as info:  # a seq the job never reached: a 4400 close with its reason
        list(client.events(job.id, after=last + 10))
    assert f"seq {last}" in info.value.message


def test_cli_version_pause_resume_cancel_list_and_logs(server, client):
    version = run_cli(server, "--version")
    assert version.returncode == 0 and version.stdout.strip() == "rltrain, version 0.1.0"

    no_budget = run_cli(server, "submit", "dqn", "CartPole-v1")
    assert no_budget.returncode == 2 and "--timesteps or --episodes" in no_budget.stderr
    too_long = run_cli(server, "submit", "dqn", "CartPole-v1", "--timesteps", "999999999")
    assert too_long.returncode == 2 and "--timesteps: at most" in too_long.stderr, too_long.stderr
    assert "total_timesteps" not in too_long.stderr
    bad_hp = run_cli(server, "submit", "dqn", "CartPole-v1", "--timesteps", "100", "--set", "gama=0.9")
    assert bad_hp.returncode == 2 and "--set gama: unknown hyperparameter" in bad_hp.stderr, bad_hp.stderr

    submitted = run_cli(server, "submit", "dqn", "CartPole-v1", "--timesteps", "1000000", "--seed", "1")
    job_id = submitted.stdout.split("submitted ")[1].split()[0]
    paused = run_cli(server, "pause", job_id)
    assert paused.returncode == 0 and job_id in paused.stdout, paused.stderr
    deadline = time.monotonic() + 60
    while client.get(job_id).status != "paused":
        assert time.monotonic() < deadline
        time.sleep(0.1)
    resumed = run_cli(server, "resume", job_id)
    assert resumed.returncode == 0 and f"{job_id}: queued" in resumed.stdout, resumed.stdout
    cancelled = run_cli(server, "cancel", job_id)
    assert cancelled.returncode == 0
    assert client.wait(job_id, timeout=60).status == "cancelled"

    narrow = {"COLUMNS": "60"}
    listing = run_cli(server, "list", "--limit", "5", env=narrow)  # piped, 60 columns: ids whole
    assert listing.returncode == 0 and f"{job_id}\tcancelled\tdqn\tCartPole-v1" in listing.stdout, listing.stdout
    as_json = json.loads(run_cli(server, "list", "--limit", "5", "--json", env=narrow).stdout)
    assert job_id in [j["id"] for j in as_json["data"]]

    stored = [json.loads(line) for line in run_cli(server, "logs", job_id).stdout.splitlines()]
    followed = [json.loads(line) for line in run_cli(server, "logs", job_id, "--follow").stdout.splitlines()]
    assert stored == followed and stored[-1]["type"] == "status"
    assert {e["type"] for e in stored} >= {"status", "log"} and all("seq" in e and "job_id" in e for e in stored)


def test_the_readmes_pause_resume_cancel_lines_work_when_followed_literally(server):
    """The README's steering block, run as written (only the port and the key differ): every call
    answers 202 with the job, none 409."""
    readme = (REPO / "README.md").read_text()
    block = readme.split("Steering a job:")[1].split("```bash\n")[1].split("```")[0]
    assert "/pause" in block and "/resume" in block and "/cancel" in block
    script = block.replace("localhost:8000", f"127.0.0.1:{server['port']}")
    env = {**os.environ, "A": f"Authorization: Bearer {OPERATOR_KEY}"}
    done = subprocess.run(["bash", "-euo", "pipefail", "-c", script], env=env, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    answers = [json.loads(line) for line in done.stdout.splitlines()]
    # each a JobPublic of the one job (an error would be {"error": {...}} with no id)
    assert len(answers) == 3 and len({a.get("id") for a in answers} - {None}) == 1, answers
    assert all(a["error"] is None for a in answers), answers
    assert answers[-1]["status"] in ("running", "cancelled")  # a running job's cancel lands within a second


def test_leaving_events_early_returns_within_a_second_sync_and_async(server, client):
    """A busy job's stream (a finished job with thousands of stored events replays as fast as the server
    sends), left after the first event: the SDK must not wait out its close handshake."""
    job = client.wait(client.submit(agent="q_learning", env="GridWorld-v0", total_episodes=3000, seed=4).id,
                      timeout=120)
    for _ in range(3):
        started = time.monotonic()
        for _event in client.events(job.id):
            break
        assert time.monotonic() - started < 1.0

    async def leave_async() -> float:
        async with AsyncClient(server["url"], api_key=OPERATOR_KEY) as c:
            started = time.monotonic()
            stream = c.events(job.id)
            async for _event in stream:
                break
            await stream.aclose()
            return time.monotonic() - started

    assert asyncio.run(leave_async()) < 1.0


def test_each_worker_warms_up_at_start_as_users_run_it(server):
    # tests.serving turns the warm-up off for the other servers; this one runs it as `serve` does by default
    log = Path(server["data_dir"]) / "serve.log"
    deadline = time.monotonic() + 90
    while log.read_text().count("warm-up took") < 2:
        assert time.monotonic() < deadline, f"no warm-up logged by both workers:\n{log.read_text()[-2000:]}"
        time.sleep(0.2)
