"""End to end through a real ``rltrain serve`` (uvicorn, SQLite file, 2 worker processes): groups,
clones and exports from the SDK (sync and async) and the CLI."""

from __future__ import annotations

import asyncio
import csv
import io
import json
import subprocess
import sys
import tarfile

import pytest

from rltrain import AsyncClient, Client, ValidationFailed
from tests.serving import OPERATOR_KEY, REPO, module_server

pytestmark = pytest.mark.timeout(240)

JOB = {"agent": "q_learning", "env": "GridWorld-v0", "total_episodes": 120,
       "eval": {"every_timesteps": 300, "episodes": 3}}


server = module_server("serve-groups")


@pytest.fixture
def client(server):
    with Client(server.url, api_key=OPERATOR_KEY) as c:
        yield c


def cli(server, *args: str) -> subprocess.CompletedProcess:
    env = {"RLTRAIN_API_URL": server.url, "RLTRAIN_API_KEY": OPERATOR_KEY, "PATH": "/usr/bin:/bin",
           "PYTHONPATH": str(REPO), "COLUMNS": "200"}
    return subprocess.run([sys.executable, "-m", "rltrain.cli", *args], capture_output=True, text=True, env=env,
                          timeout=180, cwd=server.data_dir)


def test_sdk_group_wait_statistics_exports_and_clone(client, tmp_path):
    group = client.submit_group(seeds=[0, 1, 2], **JOB)
    assert group.seeds == [0, 1, 2] and len(group.job_ids) == 3 and group.curves is None
    done = client.wait_group(group.id, timeout=120, poll_interval=0.2)
    assert done.state == "finished" and done.status["succeeded"] == 3
    curve = done.curves["eval_return_mean"]
    assert curve is not None and curve.seeds_with_data == 3 and len(curve.timestep) == len(curve.iqm)
    assert [row.seed for row in done.final.seeds] == [0, 1, 2] and done.final.final_eval_return.n == 3
    episodes = client.group(group.id, metrics=["return"], kind="episode", points=10)
    assert len(episodes.curves["return"].timestep) <= 10
    assert group.id in [g.id for g in client.list_groups().data]

    rows = list(csv.DictReader(io.StringIO(client.export_group_curves(group.id, tmp_path / "c.csv").decode())))
    assert [float(r["iqm"]) for r in rows] == pytest.approx([v for v in curve.iqm])
    with tarfile.open(fileobj=io.BytesIO(client.export_tensorboard(group.id)), mode="r:gz") as tar:
        runs = {name.split("/")[1] for name in tar.getnames() if "tfevents" in name}
    assert runs == {"seed_0", "seed_1", "seed_2"}

    first = group.job_ids[0]
    lines = client.export_metrics(first, tmp_path / "m.jsonl", format="jsonl").decode().splitlines()
    assert [json.loads(line)["seq"] for line in lines] == [m.seq for m in client.metrics(first)]
    assert (tmp_path / "m.jsonl").read_text().splitlines() == lines
    clone = client.clone(first, hyperparameters={"learning_rate": 0.25}, total_episodes=60)
    assert clone.seed == 0 and clone.hyperparameters["learning_rate"] == 0.25 and clone.total_episodes == 60
    assert client.wait(clone.id, timeout=60).status == "succeeded"
    assert clone.manifest["job"]["hyperparameters"]["learning_rate"] == 0.25
    with pytest.raises(ValidationFailed, match="job.seed"):
        client.submit_group(seeds=[1], seed=4, **JOB)


def test_async_client_groups(server):
    async def run():
        async with AsyncClient(server.url, api_key=OPERATOR_KEY) as client:
            group = await client.submit_group(n_seeds=2, **JOB)
            paused = await client.pause_group(group.id)
            assert paused.state in ("paused", "running")
            await client.resume_group(group.id)
            done = await client.wait_group(group.id, timeout=120, poll_interval=0.2)
            assert done.status["succeeded"] == 2 and done.final is not None
            onnx_less = await client.export_metrics(done.job_ids[1], format="csv", kind="eval")
            assert onnx_less.decode().startswith("seq,kind,timestep,episode,time,")

    asyncio.run(run())


def test_cli_group_submit_wait_status_export_and_clone(server, tmp_path):
    submitted = cli(server, "group", "submit", "q_learning", "GridWorld-v0", "--episodes", "120", "--eval-every", "300",
                    "--n-seeds", "3", "--wait")
    assert submitted.returncode == 0, submitted.stdout + submitted.stderr
    group_id = submitted.stdout.split("submitted group ")[1].split(":")[0]
    assert "final eval over 3 seeds: IQM" in submitted.stdout and "95% CI" in submitted.stdout
    status = cli(server, "group", "status", group_id, "--json")
    assert status.returncode == 0 and json.loads(status.stdout)["status"]["succeeded"] == 3
    assert group_id in cli(server, "group", "list").stdout
    exported = cli(server, "group", "export", group_id, "-o", str(tmp_path / "curves.csv"))
    assert exported.returncode == 0 and (tmp_path / "curves.csv").read_text().startswith("metric,kind,timestep")
    job_id = json.loads(status.stdout)["job_ids"][0]
    metrics = cli(server, "export", job_id, "--format", "csv", "-o", str(tmp_path / "m.csv"))
    assert metrics.returncode == 0 and (tmp_path / "m.csv").read_text().startswith("seq,kind")
    onnx = cli(server, "export", job_id, "--format", "onnx")
    assert onnx.returncode == 2 and "409" in onnx.stderr and "/policy" in onnx.stderr  # a tabular agent
    cloned = cli(server, "clone", job_id, "--set", "gamma=0.9", "--seed", "8", "--follow")
    assert cloned.returncode == 0, cloned.stdout + cloned.stderr
    assert "a clone of" in cloned.stdout and "succeeded" in cloned.stdout
    cancel = cli(server, "group", "cancel", group_id)
    assert cancel.returncode == 2 and "409" in cancel.stderr  # every seed has finished
    both = cli(server, "group", "submit", "q_learning", "GridWorld-v0", "--episodes", "10", "--seeds", "1,1")
    assert both.returncode == 2 and "--seeds" in both.stderr and "distinct" in both.stderr
