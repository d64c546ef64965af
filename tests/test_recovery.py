"""Nothing lost: a worker shutting down mid-job checkpoints and requeues it, and the next worker resumes
it (real Worker objects on the real database, both backends)."""

from __future__ import annotations

import threading
import time

from sqlalchemy import select

from rltrain_service.db.models import Checkpoint, CheckpointBlob, Event, Job
from rltrain_service.worker.runner import Worker
from tests.factories import add_job


def job_row(db, job_id):
    with db.read() as session:
        return session.scalar(select(Job).where(Job.id == job_id))


def test_shutdown_checkpoints_requeues_and_the_next_worker_resumes(db, settings):
    job = add_job(db, agent="dqn", env="CartPole-v1", total_episodes=None, total_timesteps=6000,
                  hyperparameters={"learning_starts": 200, "train_freq": 64, "gradient_steps": 8, "hidden_sizes": [32]},
                  eval={"every_timesteps": 2000, "episodes": 2})
    shutdown = threading.Event()
    first = Worker(settings, shutdown, name="first")
    thread = threading.Thread(target=first.run_one)
    thread.start()
    deadline = time.monotonic() + 60
    while job_row(db, job.id).progress_timesteps < 1500:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    shutdown.set()
    thread.join(30)
    assert not thread.is_alive()
    row = job_row(db, job.id)
    assert row.status == "queued" and row.attempts == 1 and row.lease_token is None
    with db.read() as session:
        saved = session.scalars(select(Checkpoint).where(Checkpoint.job_id == job.id, Checkpoint.kind == "periodic")
                                ).all()
    assert saved and saved[-1].timestep >= 1500
    stopped_at = saved[-1].timestep

    second = Worker(settings, name="second")
    assert second.run_one()
    second.db.dispose()
    first.db.dispose()
    row = job_row(db, job.id)
    assert row.status == "succeeded" and row.attempts == 2 and row.progress_timesteps >= 6000
    with db.read() as session:
        events = session.scalars(select(Event).where(Event.job_id == job.id).order_by(Event.seq)).all()
    seqs = [e.seq for e in events]
    assert seqs == list(range(1, len(seqs) + 1))
    resumed = [e for e in events if e.type == "log" and "resumes from checkpoint" in e.data["message"]]
    assert len(resumed) == 1 and f"timestep {stopped_at}" in resumed[0].data["message"]
    after_resume = [e.timestep for e in events if e.type == "metric" and e.seq > resumed[0].seq]
    assert after_resume and min(after_resume) > stopped_at  # training continued, not from zero
    assert [e.data["status"] for e in events if e.type == "status"] == [
        "queued", "running", "queued", "running", "succeeded"]


def test_a_corrupt_checkpoint_is_skipped_for_the_one_before(db, settings):
    job = add_job(db, agent="q_learning", env="GridWorld-v0", total_episodes=20_000,
                  checkpoint={"every_timesteps": 300, "keep_last": 5})
    shutdown = threading.Event()
    worker = Worker(settings, shutdown, name="w")
    thread = threading.Thread(target=worker.run_one)
    thread.start()
    while job_row(db, job.id).progress_timesteps < 1000:
        time.sleep(0.01)
    shutdown.set()
    thread.join(30)
    worker.db.dispose()
    with db.write() as session:
        newest_first = (Checkpoint.timestep.desc(), Checkpoint.pk.desc())  # the order resuming tries them in
        newest = session.scalars(select(Checkpoint).where(Checkpoint.job_id == job.id)
                                 .order_by(*newest_first)).first()
        previous = session.scalars(select(Checkpoint).where(Checkpoint.job_id == job.id, Checkpoint.pk != newest.pk)
                                   .order_by(*newest_first)).first()
        blob = session.get(CheckpointBlob, newest.id)
        blob.payload = blob.payload[:-10] + b"0123456789"  # flipped bytes, sha256 no longer matches
    resumer = Worker(settings, name="r")
    assert resumer.run_one()
    resumer.db.dispose()
    with db.read() as session:
        logs = [e.data["message"] for e in session.scalars(select(Event).where(Event.job_id == job.id,
                                                                                 Event.type == "log"))]
    assert any(newest.id in m and "corrupt" in m for m in logs), (newest.id, logs)
    assert any(f"resumes from checkpoint {previous.id}" in m for m in logs)
    assert job_row(db, job.id).status == "succeeded"
