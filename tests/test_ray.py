"""The Ray executor on a real two-node Ray cluster on loopback, against PostgreSQL, the shared record.

The cluster is Ray's own local multi-node cluster (``ray.cluster_utils.Cluster``: a head that runs no jobs
and two nodes of one CPU each, every process on 127.0.0.1, the head's port free, not Ray's default 6379,
which is Redis's here). The API is a real ``rltrain serve`` with no workers of its own; the claimer is a
real ``rltrain worker --executor ray`` process; the jobs train in Ray actors on the two nodes.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from datetime import datetime

import httpx
import pytest
from ray.cluster_utils import Cluster

from rltrain_service.db.engine import Database
from rltrain_service.db.migrate import upgrade_to_head
from rltrain_service.jobs.capacity import live_nodes
from rltrain_service.jobs.store import get_job
from tests.conftest import _postgres_schema_url
from tests.factories import add_job, wait_until
from tests.serving import AUTH, REPO, Server, free_port, start_server

pytestmark = [pytest.mark.postgres, pytest.mark.timeout(300)]

#: Cluster start-up here: about 15 s and 550 MiB for the head, less for each node.
CLUSTER_START_SECONDS = 90
FAST = {"RLTRAIN_HEARTBEAT_INTERVAL": "0.2", "RLTRAIN_POLL_INTERVAL": "0.1", "RLTRAIN_LEASE_SECONDS": "3",
        "RLTRAIN_RAY_STOP_GRACE_SECONDS": "2", "RLTRAIN_WARM_UP": "false"}
PPO = {"agent": "ppo", "env": "CartPole-v1", "eval": {"every_timesteps": None, "episodes": 2},
       "hyperparameters": {"n_steps": 256, "batch_size": 64, "n_epochs": 2}}


@pytest.fixture(scope="module")
def cluster() -> Iterator[Cluster]:
    # Keep Ray on loopback (it rewrites 127.0.0.1 to the host's routable address otherwise), and let the
    # actors import the tests' plugin agent.
    saved = {k: os.environ.get(k) for k in ("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "PYTHONPATH")}
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), saved["PYTHONPATH"]) if p)
    started = time.monotonic()
    nodes = Cluster(initialize_head=True, connect=False, head_node_args={
        "num_cpus": 0, "gcs_server_port": free_port(), "node_ip_address": "127.0.0.1", "include_dashboard": False})
    for _ in range(2):
        nodes.add_node(num_cpus=1, node_ip_address="127.0.0.1")
    took = time.monotonic() - started
    assert took < CLUSTER_START_SECONDS, f"the Ray cluster took {took:.0f} s to start"
    try:
        yield nodes
    finally:
        nodes.shutdown()
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


@pytest.fixture(scope="module")
def database() -> Iterator[str]:
    schema = _postgres_schema_url()
    url = next(schema)
    upgrade_to_head(url)
    yield url
    schema.close()


@pytest.fixture(scope="module")
def server(tmp_path_factory, database, cluster) -> Iterator[Server]:
    running = start_server(tmp_path_factory.mktemp("ray-api"), workers=0, database=database, **FAST)
    yield running
    running.stop()


class Claimer:
    """A real ``rltrain worker --executor ray`` process."""

    def __init__(self, server: Server, address: str):
        env = {**os.environ, **FAST, "RLTRAIN_DATABASE_URL": server.database_url, "PYTHONPATH": str(REPO),
               "RLTRAIN_PLUGINS": '["tests.plugins.faulty_agent"]'}
        self.log_path = server.data_dir / f"claimer-{time.monotonic_ns()}.log"
        self.log = open(self.log_path, "w")
        self.proc = subprocess.Popen([sys.executable, "-m", "rltrain.cli", "worker", "--executor", "ray",
                                      "--ray-address", address], env=env, stdout=self.log,
                                     stderr=subprocess.STDOUT, start_new_session=True)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(40)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.log.close()


@pytest.fixture
def claimer(server, cluster) -> Iterator[Claimer]:
    running = Claimer(server, cluster.address)
    yield running
    running.stop()


@pytest.fixture
def db(database) -> Iterator[Database]:
    handle = Database(database)
    yield handle
    handle.dispose()


def submit(server: Server, **spec) -> str:
    body = {**PPO, "seed": 0, **spec}
    response = httpx.post(f"{server.url}/api/v1/jobs", json=body, headers=AUTH, timeout=10)
    assert response.status_code == 201, response.text
    return response.json()["id"]


def job(server: Server, job_id: str) -> dict:
    return httpx.get(f"{server.url}/api/v1/jobs/{job_id}", headers=AUTH, timeout=10).json()


def at(timestamp: str) -> datetime:
    return datetime.fromisoformat(timestamp)


def node_of(server: Server, job_id: str) -> str | None:
    node = job(server, job_id)["manifest"]["node"]
    return node["node_id"] if node else None


def test_jobs_spread_over_both_nodes_and_a_third_waits_for_room(server, claimer, db):
    ids = [submit(server, total_timesteps=8000, seed=i) for i in range(3)]
    for job_id in ids:
        wait_until(lambda j=job_id: job(server, j)["status"] == "succeeded", timeout=180, what=f"{job_id} succeeds")
    jobs = sorted((job(server, j) for j in ids), key=lambda j: at(j["started_at"]))
    first, second, third = jobs
    when = [(at(j["started_at"]), at(j["finished_at"])) for j in jobs]
    # two nodes of one CPU each: the first two ran at once, each on a node of its own ...
    assert when[1][0] < when[0][1], when
    assert first["manifest"]["node"]["node_id"] != second["manifest"]["node"]["node_id"]
    # ... and the third was not claimed until one of them had finished and given its node back
    assert when[2][0] >= min(when[0][1], when[1][1]), when
    assert {j["manifest"]["executor"] for j in jobs} == {"ray"} and all(j["attempts"] == 1 for j in jobs)
    # it ran in the warm actor that job had finished with
    assert third["manifest"]["node"]["pid"] in {first["manifest"]["node"]["pid"], second["manifest"]["node"]["pid"]}


def test_a_job_no_node_can_run_is_refused_or_waits_with_the_reason(server, claimer, db):
    # once the claimer has registered the cluster's nodes, the API refuses what none of them has
    wait_until(lambda: any(kind == "ray" for kind, _ in live_nodes(db)), timeout=60, what="the claimer registers")
    refused = httpx.post(f"{server.url}/api/v1/jobs", headers=AUTH, json={
        **PPO, "total_timesteps": 1000, "resources": {"num_cpus": 8}})
    assert refused.status_code == 422
    assert refused.json()["error"]["detail"][0]["loc"] == ["resources", "num_cpus"]
    refused = httpx.post(f"{server.url}/api/v1/jobs", headers=AUTH, json={
        **PPO, "total_timesteps": 1000, "resources": {"num_gpus": 1}})
    assert refused.status_code == 422
    assert refused.json()["error"]["detail"][0]["loc"] == ["resources", "num_gpus"]
    assert "1 GPUs" in refused.json()["error"]["message"]

    # one that reached the queue anyway (queued before any executor was running) waits, saying why
    waiting = add_job(db, owner="operator", resources={"num_cpus": 4}).id
    row = wait_until(lambda: (r := get_job(db, waiting)).queued_reason and r, timeout=30, what="a queued_reason")
    assert row.status == "queued" and "4 CPUs" in row.queued_reason
    public = job(server, waiting)
    assert public["status"] == "queued" and public["queued_reason"] == row.queued_reason
    # and the jobs behind it still run
    behind = submit(server, total_timesteps=1000)
    wait_until(lambda: job(server, behind)["status"] == "succeeded", timeout=120, what="the job behind it runs")
    assert get_job(db, waiting).status == "queued"


@pytest.mark.parametrize("action, status", [("cancel", "cancelled"), ("pause", "paused")])
def test_cancel_and_pause_land_within_5_s(server, claimer, action, status):
    job_id = submit(server, total_timesteps=500_000)
    wait_until(lambda: job(server, job_id)["progress"]["timesteps"] > 500, timeout=120, what="training on Ray")
    asked = time.monotonic()
    assert httpx.post(f"{server.url}/api/v1/jobs/{job_id}/{action}", headers=AUTH).status_code in (200, 202)
    wait_until(lambda: job(server, job_id)["status"] == status, timeout=5, what=f"{action} lands")
    assert time.monotonic() - asked < 5
    if action == "pause":  # and it resumes where it stopped
        assert httpx.post(f"{server.url}/api/v1/jobs/{job_id}/resume", headers=AUTH).status_code in (200, 202)
        wait_until(lambda: job(server, job_id)["status"] == "running", timeout=60, what="resumed on Ray")
        assert httpx.post(f"{server.url}/api/v1/jobs/{job_id}/cancel", headers=AUTH).status_code in (200, 202)
        wait_until(lambda: job(server, job_id)["status"] == "cancelled", timeout=10, what="cancelled")


#: Another Ray driver that takes every CPU of the cluster with actors of its own, so that the claimer's
#: next actor waits for room (the claimer counts only its own actors against the nodes' totals).
HOG = """
import ray, sys, time
ray.init(address=sys.argv[1], namespace="hog", log_to_driver=False)
Hog = ray.remote(num_cpus=1)(type("Hog", (), {"ping": lambda self: 1}))
hogs = [Hog.remote() for _ in range(int(sys.argv[2]))]
ray.get([h.ping.remote() for h in hogs])
print("ready", flush=True)
time.sleep(600)
"""


@pytest.mark.parametrize("action, status", [("cancel", "cancelled"), ("pause", "paused")])
def test_a_stop_asked_before_the_actor_starts_lands_at_once(server, claimer, cluster, action, status):
    env = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
    hog = subprocess.Popen([sys.executable, "-c", HOG, cluster.address, str(len(cluster.worker_nodes))],
                           stdout=subprocess.PIPE, text=True, env=env, start_new_session=True)
    try:
        assert hog.stdout is not None and hog.stdout.readline().strip() == "ready"
        job_id = submit(server, total_timesteps=500_000)
        wait_until(lambda: job(server, job_id)["status"] == "running", timeout=60, what="claimed")
        time.sleep(1.0)  # its actor waits for a CPU
        assert node_of(server, job_id) is None
        asked = time.monotonic()
        assert httpx.post(f"{server.url}/api/v1/jobs/{job_id}/{action}", headers=AUTH).status_code in (200, 202)
        wait_until(lambda: job(server, job_id)["status"] == status, timeout=5, what=f"{action} lands")
        assert time.monotonic() - asked < 5
    finally:
        os.killpg(hog.pid, signal.SIGKILL)
        hog.wait(10)
    if action == "pause":  # nothing was lost: it resumes and trains once there is room
        assert httpx.post(f"{server.url}/api/v1/jobs/{job_id}/resume", headers=AUTH).status_code in (200, 202)
        wait_until(lambda: job(server, job_id)["progress"]["timesteps"] > 500, timeout=120, what="resumed")
        assert httpx.post(f"{server.url}/api/v1/jobs/{job_id}/cancel", headers=AUTH).status_code in (200, 202)
        wait_until(lambda: job(server, job_id)["status"] == "cancelled", timeout=10, what="cancelled")


def test_a_job_deaf_to_its_cancel_is_killed_after_the_grace_period(server, claimer):
    response = httpx.post(f"{server.url}/api/v1/jobs", headers=AUTH, json={
        "agent": "faulty", "env": "GridWorld-v0", "total_episodes": 10, "seed": 0,
        "hyperparameters": {"fail_after_steps": 0, "hang_seconds": 120}})
    job_id = response.json()["id"]
    wait_until(lambda: job(server, job_id)["status"] == "running" and node_of(server, job_id), timeout=120,
               what="the hanging job runs on Ray")
    asked = time.monotonic()
    httpx.post(f"{server.url}/api/v1/jobs/{job_id}/cancel", headers=AUTH)
    wait_until(lambda: job(server, job_id)["status"] == "cancelled", timeout=15, what="the backstop cancels it")
    assert time.monotonic() - asked < 2 + 5  # the grace period, then ray.kill and the claimer's record
    log = httpx.get(f"{server.url}/api/v1/jobs/{job_id}/events?type=log", headers=AUTH).json()
    assert any("Ray actor was killed" in e["data"]["message"] for e in log["data"])


def test_a_node_that_dies_mid_job_its_job_resumes_on_the_other_node(server, claimer, cluster, db):
    job_id = submit(server, total_timesteps=30_000, checkpoint={"every_timesteps": 2048, "every_seconds": None})
    wait_until(lambda: any(c["kind"] == "periodic" for c in httpx.get(
        f"{server.url}/api/v1/jobs/{job_id}/checkpoints", headers=AUTH).json()["data"]), timeout=180,
        what="a periodic checkpoint on Ray")
    victim = node_of(server, job_id)
    node = next(n for n in cluster.worker_nodes if n.node_id == victim)
    try:
        cluster.remove_node(node, allow_graceful=False)  # every process of that node, killed
        done = wait_until(lambda: (j := job(server, job_id))["status"] == "succeeded" and j, timeout=240,
                          what="the job succeeds on the other node")
        assert done["attempts"] == 2
        assert done["manifest"]["node"]["node_id"] != victim
        assert done["last_resume"]["checkpoint_id"] is not None and done["last_resume"]["timestep"] >= 2048
    finally:
        cluster.add_node(num_cpus=1, node_ip_address="127.0.0.1")


def test_kill_9_of_the_claimer_loses_no_job(server, cluster, db):
    first = Claimer(server, cluster.address)
    try:
        job_id = submit(server, total_timesteps=20_000, checkpoint={"every_timesteps": 2048, "every_seconds": None})
        wait_until(lambda: job(server, job_id)["progress"]["timesteps"] > 3000, timeout=180, what="training on Ray")
        os.killpg(first.proc.pid, signal.SIGKILL)  # the driver dies, and Ray ends the actors it owns
        first.proc.wait(10)
    finally:
        first.stop()
    second = Claimer(server, cluster.address)
    try:
        done = wait_until(lambda: (j := job(server, job_id))["status"] == "succeeded" and j, timeout=240,
                          what="the next claimer finishes the job")
        assert done["attempts"] == 2 and done["last_resume"]["timestep"] >= 2048
    finally:
        second.stop()


def test_a_ray_address_that_does_not_answer_exits_non_zero_at_once(tmp_path):
    env = {**os.environ, "RLTRAIN_DATA_DIR": str(tmp_path), "PYTHONPATH": str(REPO)}
    started = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "rltrain.cli", "worker", "--executor", "ray", "--ray-address",
                           f"127.0.0.1:{free_port()}"], env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode != 0
    assert "no Ray cluster answers at 127.0.0.1:" in done.stderr
    assert time.monotonic() - started < 30


def test_sigterm_to_the_claimer_hands_its_running_job_back(server, cluster):
    claimer = Claimer(server, cluster.address)
    try:
        job_id = submit(server, total_timesteps=500_000)
        wait_until(lambda: job(server, job_id)["progress"]["timesteps"] > 500, timeout=180, what="training on Ray")
        claimer.proc.send_signal(signal.SIGTERM)
        assert claimer.proc.wait(30) == 0
        row = job(server, job_id)
        assert row["status"] == "queued"  # handed back with a checkpoint, not left to its lease
        checkpoints = httpx.get(f"{server.url}/api/v1/jobs/{job_id}/checkpoints", headers=AUTH).json()["data"]
        assert any(c["kind"] == "periodic" for c in checkpoints)
        httpx.post(f"{server.url}/api/v1/jobs/{job_id}/cancel", headers=AUTH)
    finally:
        claimer.stop()


def test_serve_with_the_ray_executor_trains_on_the_cluster(tmp_path, cluster):
    schema = _postgres_schema_url()
    url = next(schema)
    try:
        server = Server(tmp_path, free_port(), 2, {**FAST, "RLTRAIN_EXECUTOR": "ray",
                                                   "RLTRAIN_RAY_ADDRESS": cluster.address}, database=url).start()
        try:
            job_id = submit(server, total_timesteps=3000)
            done = wait_until(lambda: (j := job(server, job_id))["status"] == "succeeded" and j, timeout=180,
                              what="serve's Ray claimer runs the job")
            assert done["manifest"]["executor"] == "ray" and done["manifest"]["node"]["node_id"]
            assert "the Ray cluster at" in (tmp_path / "serve.log").read_text()
        finally:
            server.stop()
            assert server.proc.returncode == 0
    finally:
        schema.close()
