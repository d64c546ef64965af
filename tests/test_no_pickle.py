"""A pickle whose unpickling would write a marker file, put everywhere a checkpoint is read from: the
API (download, predict, policy), a worker resuming the job, and the SDK. The marker never appears."""

from __future__ import annotations

import hashlib
import pickle

import pytest
from sqlalchemy import select

from rltrain import CheckpointFormatError, Policy
from rltrain_service.db.models import Checkpoint, Job, utcnow
from rltrain_service.jobs.checkpoint_store import checkpoint_store
from rltrain_service.worker.runner import Worker
from tests.factories import gridworld_spec

API = "/api/v1"


class WritesMarker:
    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (open, (str(self.path), "w"))


def test_a_pickle_planted_as_a_checkpoint_never_runs(api, db, settings, tmp_path):
    marker = tmp_path / "unpickled-marker"
    payload = pickle.dumps(WritesMarker(marker))
    job_id = api.post(f"{API}/jobs", json=gridworld_spec(total_episodes=50)).json()["id"]
    with db.write() as session:  # planted with a matching sha256, so only its format can betray it
        session.add(Checkpoint(id="ckpt_evil", job_id=job_id, kind="periodic", timestep=10, episode=1,
                               eval_return=9e9, sha256=hashlib.sha256(payload).hexdigest(),
                               size_bytes=len(payload), created_at=utcnow()))
        checkpoint_store(db).put(session, "ckpt_evil", payload)

    downloaded = api.get(f"{API}/jobs/{job_id}/checkpoints/ckpt_evil/download")
    assert downloaded.status_code == 200 and downloaded.content == payload  # bytes are served, never parsed
    for response in (api.post(f"{API}/jobs/{job_id}/predict", json={"observations": [0], "checkpoint": "ckpt_evil"}),
                     api.get(f"{API}/jobs/{job_id}/policy", params={"checkpoint": "best"})):
        assert response.status_code == 409 and "cannot be read" in response.json()["error"]["message"]

    with pytest.raises(CheckpointFormatError):
        Policy.from_bytes(payload)
    path = tmp_path / "model.safetensors"
    path.write_bytes(payload)
    with pytest.raises(CheckpointFormatError):
        Policy.from_file(str(path))

    worker = Worker(settings, name="w")  # resuming: the planted checkpoint is skipped, training starts over
    assert worker.run_one()
    worker.db.dispose()
    with db.read() as session:
        assert session.scalar(select(Job.status).where(Job.id == job_id)) == "succeeded"
    assert not marker.exists()
