"""Where checkpoint bytes live: the one interface every reader and writer of them goes through.

A checkpoint's metadata (job, kind, timestep, sha256, size, the seq of its event) is a row of the
``checkpoints`` table, written in the same transaction as the job's events. Its bytes are the store's:
``put`` runs inside that transaction (so bytes and row commit together), ``delete`` inside the one that
prunes the row, and ``read`` returns the bytes checked against the recorded sha256. The first (and
default) store keeps them in the database (``checkpoint_blobs``), so one SQLite file holds everything; an
object store would implement the same three methods.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from typing import Protocol

from sqlalchemy import delete, insert, select
from sqlalchemy.orm import Session

from rltrain_service.db.engine import Database
from rltrain_service.db.models import CHECKPOINT_BLOBS, CheckpointBlob


class CorruptCheckpoint(Exception):
    """A checkpoint's bytes are missing or do not match its recorded sha256."""

    def __init__(self, checkpoint_id: str, why: str):
        super().__init__(f"checkpoint '{checkpoint_id}' is corrupt ({why})")
        self.checkpoint_id = checkpoint_id
        self.why = why


class CheckpointStore(Protocol):
    def put(self, session: Session, checkpoint_id: str, payload: bytes) -> None:
        """Store the bytes, inside the transaction that adds the checkpoint's row."""
        ...

    def delete(self, session: Session, checkpoint_ids: Sequence[str]) -> None:
        """Drop the bytes, inside the transaction that removes the rows."""
        ...

    def fetch(self, checkpoint_id: str) -> bytes | None:
        """The stored bytes, unchecked; None when there are none."""
        ...


class DatabaseCheckpointStore:
    """Checkpoint bytes in the service's own database, one row of ``checkpoint_blobs`` each."""

    def __init__(self, db: Database):
        self.db = db

    def put(self, session: Session, checkpoint_id: str, payload: bytes) -> None:
        session.execute(insert(CHECKPOINT_BLOBS), [{"checkpoint_id": checkpoint_id, "payload": payload}])

    def delete(self, session: Session, checkpoint_ids: Sequence[str]) -> None:
        if checkpoint_ids:
            session.execute(delete(CHECKPOINT_BLOBS).where(CheckpointBlob.checkpoint_id.in_(checkpoint_ids)))

    def fetch(self, checkpoint_id: str) -> bytes | None:
        with self.db.read() as session:
            return session.scalar(select(CheckpointBlob.payload).where(CheckpointBlob.checkpoint_id == checkpoint_id))


def read_verified(store: CheckpointStore, checkpoint_id: str, sha256: str) -> bytes:
    """The checkpoint's bytes, checked against ``sha256``; raises ``CorruptCheckpoint``."""
    payload = store.fetch(checkpoint_id)
    if payload is None:
        raise CorruptCheckpoint(checkpoint_id, "its bytes are missing")
    if hashlib.sha256(payload).hexdigest() != sha256:
        raise CorruptCheckpoint(checkpoint_id, "its bytes do not match the recorded sha256")
    return payload


def checkpoint_store(db: Database) -> CheckpointStore:
    """The store the service uses for this database (today always the database itself)."""
    return DatabaseCheckpointStore(db)
