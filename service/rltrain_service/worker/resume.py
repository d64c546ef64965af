"""Finding where a requeued job picks up: its newest checkpoint that is intact and resumable."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import select

from rltrain.checkpoint import CheckpointFormatError, read_checkpoint
from rltrain_service.db.engine import Database
from rltrain_service.db.models import Checkpoint
from rltrain_service.jobs.checkpoint_store import CheckpointStore, CorruptCheckpoint, read_verified
from rltrain_service.jobs.queue import add_log

log = logging.getLogger("rltrain.worker")


@dataclass(frozen=True)
class ResumePoint:
    checkpoint_id: str
    event_seq: int | None  # the seq of its checkpoint event: the history after it was the lost attempt's
    tensors: dict[str, np.ndarray]
    metadata: dict[str, Any]

    @property
    def timesteps(self) -> int:
        return int(self.metadata["context"]["timesteps"])

    @property
    def episodes(self) -> int:
        return int(self.metadata["context"]["episodes"])


@dataclass(frozen=True)
class ResumeSearch:
    """What a requeued job resumes from: its newest good checkpoint (None: from the start), and how many
    newer ones were skipped as corrupt."""

    point: ResumePoint | None
    corrupt: int


def latest_resume_point(db: Database, store: CheckpointStore, job_id: str) -> ResumeSearch:
    """The newest good checkpoint with training state, if any.

    A checkpoint whose bytes do not match its sha256, or that does not decode, is skipped (and the
    skip is logged to the job's events); the one before it is used instead.
    """
    with db.read() as session:
        rows = session.execute(
            select(Checkpoint.id, Checkpoint.sha256, Checkpoint.event_seq).where(Checkpoint.job_id == job_id)
            .order_by(Checkpoint.timestep.desc(), Checkpoint.pk.desc())
        ).all()
    corrupt = 0
    for checkpoint_id, sha256, event_seq in rows:
        try:
            checkpoint = read_checkpoint(read_verified(store, checkpoint_id, sha256))
        except CorruptCheckpoint as exc:
            _skip(db, job_id, checkpoint_id, exc.why)
            corrupt += 1
            continue
        except CheckpointFormatError as exc:
            _skip(db, job_id, checkpoint_id, str(exc))
            corrupt += 1
            continue
        if "context" in checkpoint.metadata and "state" in checkpoint.metadata:
            return ResumeSearch(ResumePoint(checkpoint_id, event_seq, checkpoint.tensors, checkpoint.metadata), corrupt)
    return ResumeSearch(None, corrupt)


def _skip(db: Database, job_id: str, checkpoint_id: str, why: str) -> None:
    message = f"checkpoint {checkpoint_id} is corrupt ({why}); not resuming from it"
    log.warning("job %s: %s", job_id, message)
    add_log(db, job_id, "warning", message)
