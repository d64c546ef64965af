"""Finding where a requeued job picks up: its newest checkpoint that is intact and resumable."""

from __future__ import annotations

import hashlib
import logging
from typing import Any

import numpy as np
from sqlalchemy import select

from rltrain._checkpoint import CheckpointFormatError, read_checkpoint
from rltrain_service.db.engine import Database
from rltrain_service.db.models import Checkpoint
from rltrain_service.jobs.queue import add_log

log = logging.getLogger("rltrain.worker")


def latest_resume_point(db: Database, job_id: str) -> tuple[str, dict[str, np.ndarray], dict[str, Any]] | None:
    """(checkpoint id, tensors, metadata) of the newest good checkpoint with training state, or None.

    A checkpoint whose bytes do not match its sha256, or that does not decode, is skipped (and the
    skip is logged to the job's events); the one before it is used instead.
    """
    with db.read() as session:
        rows = session.execute(
            select(Checkpoint.pk, Checkpoint.id, Checkpoint.sha256).where(Checkpoint.job_id == job_id)
            .order_by(Checkpoint.timestep.desc(), Checkpoint.pk.desc())
        ).all()
    for pk, checkpoint_id, sha256 in rows:
        with db.read() as session:
            payload = session.scalar(select(Checkpoint.payload).where(Checkpoint.pk == pk))
        if payload is None:
            continue
        if hashlib.sha256(payload).hexdigest() != sha256:
            _skip(db, job_id, checkpoint_id, "its bytes do not match the recorded sha256")
            continue
        try:
            checkpoint = read_checkpoint(payload)
        except CheckpointFormatError as exc:
            _skip(db, job_id, checkpoint_id, str(exc))
            continue
        if "context" in checkpoint.metadata and "state" in checkpoint.metadata:
            return checkpoint_id, checkpoint.tensors, checkpoint.metadata
    return None


def _skip(db: Database, job_id: str, checkpoint_id: str, why: str) -> None:
    message = f"checkpoint {checkpoint_id} is corrupt ({why}); not resuming from it"
    log.warning("job %s: %s", job_id, message)
    add_log(db, job_id, "warning", message)
