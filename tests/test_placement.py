"""A job's ``resources`` and ``device``: validated at submission, placed by the claim, explained while queued.

On both backends, with the real app and a real local ``Worker`` (the Ray executor's own tests are
tests/test_ray.py)."""

from __future__ import annotations

from datetime import timedelta

import pytest
import torch
from sqlalchemy import update

from rltrain_service.db.models import Executor, utcnow
from rltrain_service.jobs import capacity
from rltrain_service.jobs.capacity import (
    LIVE_SECONDS,
    Node,
    job_need,
    live_nodes,
    never_reason,
    register_executor,
    this_machine,
)
from rltrain_service.jobs.resolve import estimate_job
from rltrain_service.jobs.store import get_job
from rltrain_service.spec import JobSpec
from rltrain_service.worker.runner import Worker
from tests.factories import add_job, gridworld_spec

GIB = 2**30


def _error(reply) -> tuple[list, str]:
    body = reply.json()["error"]
    return body["detail"][0]["loc"], body["message"]


def test_resources_default_and_memory_defaults_to_the_estimate(api):
    job = api.post("/api/v1/jobs", json=gridworld_spec()).json()
    assert job["resources"] == {"num_cpus": 1.0, "num_gpus": 0.0, "memory": None} and job["device"] == "auto"
    spec = JobSpec.model_validate({k: job[k] for k in JobSpec.model_fields})
    assert job_need(spec).memory == estimate_job(spec).memory_bytes
    fractional = api.post("/api/v1/jobs", json=gridworld_spec(resources={"num_cpus": 0.5, "num_gpus": 0.25}))
    assert fractional.status_code == 201 and fractional.json()["resources"]["num_gpus"] == 0.25


def test_bad_resources_and_devices_are_422s_naming_the_field(api):
    for resources, field in (({"num_cpus": 0}, "num_cpus"), ({"num_gpus": -1}, "num_gpus"),
                             ({"memory": 10}, "memory"), ({"cpus": 1}, "cpus")):
        reply = api.post("/api/v1/jobs", json=gridworld_spec(resources=resources))
        assert reply.status_code == 422, resources
        assert _error(reply)[0][-1] == field
    too_little = api.post("/api/v1/jobs", json=gridworld_spec(resources={"memory": 2**20}))
    assert too_little.status_code == 422
    loc, message = _error(too_little)
    assert loc == ["resources", "memory"] and "less than the job needs" in message
    for device in ("gpu", "cuda:x", "tpu"):
        assert _error(api.post("/api/v1/jobs", json=gridworld_spec(device=device)))[0][-1] == "device"
    cuda = api.post("/api/v1/jobs", json=gridworld_spec(device="cuda:0"))
    assert cuda.status_code == 422 and _error(cuda)[0] == ["device"]
    assert "needs a GPU: set resources.num_gpus" in _error(cuda)[1]
    on_a_gpu = api.post("/api/v1/jobs", json=gridworld_spec(device="cuda:0", resources={"num_gpus": 1}))
    assert on_a_gpu.status_code == 201 and on_a_gpu.json()["device"] == "cuda:0"  # no executor yet: it may come
    assert api.post("/api/v1/jobs", json=gridworld_spec(device="cpu")).status_code == 201
    packed = api.post("/api/v1/groups", json={"job": {"agent": "ppo", "env": "CartPole-v1", "total_timesteps": 1000,
                                                      "resources": {"num_gpus": 1}}, "n_seeds": 2, "pack": 2})
    assert packed.status_code == 422 and _error(packed) == (["pack"], _error(packed)[1])
    assert "packed seeds train on the CPU" in _error(packed)[1]


def test_the_api_refuses_what_no_live_executor_could_ever_run(api, db):
    big = gridworld_spec(resources={"num_cpus": 64})
    assert api.post("/api/v1/jobs", json=big).status_code == 201  # no executor running: it may come
    register_executor(db, "w1", "local", [Node("a", 2, 0, 8 * GIB)])
    register_executor(db, "w2", "ray", [Node("b", 4, 1, 16 * GIB), Node("c", 8, 0, 4 * GIB)])
    refused = api.post("/api/v1/jobs", json=big)
    assert refused.status_code == 422
    loc, message = _error(refused)
    assert loc == ["resources", "num_cpus"] and "64 CPUs" in message
    assert api.post("/api/v1/jobs", json=gridworld_spec(resources={"num_cpus": 8})).status_code == 201
    assert api.post("/api/v1/jobs", json=gridworld_spec(resources={"num_gpus": 1})).status_code == 201
    # GPUs on one node, CPUs on another: no single node has both
    both = api.post("/api/v1/jobs", json=gridworld_spec(resources={"num_cpus": 8, "num_gpus": 1}))
    assert both.status_code == 422
    group = api.post("/api/v1/groups", json={"job": {k: v for k, v in big.items() if k != "seed"}, "n_seeds": 2})
    assert group.status_code == 422 and _error(group)[0] == ["job", "resources", "num_cpus"]
    # an executor that stopped renewing its row no longer counts
    with db.write() as session:
        session.execute(update(Executor).values(seen_at=utcnow() - timedelta(seconds=LIVE_SECONDS + 1)))
    assert live_nodes(db) == []
    assert api.post("/api/v1/jobs", json=big).status_code == 201


def test_never_reason_names_what_the_largest_node_lacks():
    from rltrain_service.jobs.capacity import Need

    nodes = [Node("a", 2, 0, 8 * GIB), Node("b", 1, 1, 4 * GIB)]
    assert never_reason(Need(2, 0, GIB), nodes, "x") is None
    assert never_reason(Need(1, 1, GIB), nodes, "x") is None
    assert never_reason(Need(9, 9, GIB), [], "x") is None  # nothing known: nothing refused
    field, message = never_reason(Need(2, 1, GIB), nodes, "the cluster")
    assert field == "num_cpus" and "no node of the cluster" in message and "2 CPUs (it has 1)" in message
    assert never_reason(Need(1, 0, 32 * GIB), nodes, "x")[0] == "memory"
    assert never_reason(Need(1, 2, GIB), nodes, "x")[0] == "num_gpus"


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine's torch has CUDA")
def test_a_gpu_job_on_a_worker_whose_torch_has_no_cuda_fails_at_once_with_device_unavailable(settings, db,
                                                                                               monkeypatch):
    """The machine counts a GPU (faked here, at the edge: hardware detection) that torch cannot use, as a
    CPU build of torch on a GPU machine would: the job is placed, and fails with the reason instead of
    training on the CPU unasked."""
    monkeypatch.setattr(capacity, "_cuda_devices", lambda: 1)
    job = add_job(db, device="cuda", resources={"num_gpus": 1})
    worker = Worker(settings, name="gpu-less-worker")
    try:
        assert worker.run_one()
    finally:
        worker.db.dispose()
    failed = get_job(db, job.id)
    assert (failed.status, failed.error_code) == ("failed", "device_unavailable")
    assert failed.error_message.startswith("device 'cuda': this worker has no CUDA device")


def test_a_local_worker_skips_what_its_machine_lacks_and_says_why(settings, db):
    machine = this_machine()
    too_big = add_job(db, resources={"num_cpus": machine.num_cpus + 1}, priority=5)
    fits = add_job(db, seed=1)
    worker = Worker(settings, name="placement-worker")
    try:
        assert worker.run_one()  # runs the job that fits, behind the one that does not
        assert get_job(db, fits.id).status == "succeeded"
        waiting = get_job(db, too_big.id)
        assert waiting.status == "queued" and waiting.attempts == 0
        assert f"lacks {machine.num_cpus + 1:g} CPUs" in waiting.queued_reason
        assert not worker.run_one()  # and nothing else to take: the reason is written once
        assert [kind for kind, _ in live_nodes(db)] == ["local"]
    finally:
        worker.db.dispose()
    from rltrain_service.jobs.events import events_after

    with db.read() as session:
        logs = events_after(session, too_big.id, 0, 100, type_="log")
    assert len(logs) == 1 and logs[0].data["message"].startswith("waiting: ")
