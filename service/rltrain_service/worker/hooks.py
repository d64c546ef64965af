"""The worker's side of ``TrainingHooks``: metrics batched into the database, checkpoints stored,
the stop flag that cancel, shutdown or a lost lease raise."""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from rltrain.checkpoint import write_checkpoint
from rltrain_service.db.engine import Database
from rltrain_service.db.faults import retry_transient
from rltrain_service.jobs.checkpoint_store import CheckpointStore
from rltrain_service.jobs.events import NewEvent
from rltrain_service.jobs.queue import Claim, NewCheckpoint, ProgressUpdate, record_progress, save_checkpoint
from rltrain_service.jobs.status import StopReason
from rltrain_service.worker import write_thread

MAX_BATCH = 500


class JobHooks:
    """Buffers metrics and flushes them with the job's progress every ``flush_interval`` seconds."""

    def __init__(self, db: Database, store: CheckpointStore, claim: Claim, flush_interval: float, keep_last: int,
                 stop: threading.Event, retry_seconds: float = 30.0):
        self.db = db
        # How long a write is retried through a transient database fault before the attempt gives up
        # (db/faults.py) and hands the job back to the queue.
        self.retry_seconds = retry_seconds
        self.store = store
        self.claim = claim
        self.flush_interval = flush_interval
        self.keep_last = keep_last
        self.stop = stop
        self.stop_reason: StopReason | None = None
        self.pending: list[NewEvent] = []
        self.timesteps = 0
        self.episodes = 0
        self.steps_per_second: float | None = None
        self.result: dict[str, Any] = {}
        self._recent: deque[float] = deque(maxlen=100)  # returns of the last 100 episodes; averaged at flush
        self._last_flush = time.monotonic()
        self._rate_mark = (time.monotonic(), 0)
        # The newest "best" checkpoint not yet written, with the events that came before it.
        self._best: NewCheckpoint | None = None

    def metric(self, kind: str, timestep: int, episode: int, values: dict[str, float]) -> None:
        self.pending.append(NewEvent("metric", {"values": values}, kind=kind, timestep=timestep, episode=episode))
        if kind == "eval":
            mean = values["eval_return_mean"]
            self.result["last_eval_return"] = mean
            best = self.result.get("best_eval_return")
            self.result["best_eval_return"] = mean if best is None else max(best, mean)
        elif kind == "episode":
            self._recent.append(values["return"])
        if len(self.pending) >= MAX_BATCH:
            self.flush()

    def progress(self, timestep: int, episode: int) -> None:
        self.timesteps, self.episodes = timestep, episode
        now = time.monotonic()
        if now - self._last_flush >= self.flush_interval:
            self.flush()

    def should_stop(self) -> bool:
        return self.stop.is_set()

    def request_stop(self, reason: StopReason) -> None:
        """Stop training at its next poll; the first reason given is the one that counts."""
        if self.stop_reason is None:
            self.stop_reason = reason
        self.stop.set()

    def checkpoint_before_stop(self) -> bool:
        return self.stop_reason is not None and self.stop_reason.checkpoints_first

    def _write(self, what: str, write: Callable[[], object]) -> None:
        """One write transaction, retried through transient faults (each try writes the same batch), on
        the process's write thread where it has one (worker/write_thread.py)."""
        write_thread.run(lambda: retry_transient(write, what=f"job {self.claim.job_id}: {what}",
                                                 budget_seconds=self.retry_seconds))

    def flush(self) -> None:
        """Write the buffered metrics, a waiting best checkpoint and the job's progress, in one transaction."""
        progress = self.take_progress()
        self._write("writing metrics", lambda: record_progress(self.db, self.store, self.claim, progress))

    def take_progress(self) -> ProgressUpdate:
        """What the next write should carry: the buffered events, a waiting best checkpoint and the job's
        progress. The worker hands the last one to the transaction that ends the job."""
        now = time.monotonic()
        mark_time, mark_steps = self._rate_mark
        if now - mark_time >= 0.5 or (self.steps_per_second is None and now > mark_time):
            self.steps_per_second = (self.timesteps - mark_steps) / (now - mark_time)
            self._rate_mark = (now, self.timesteps)
        if self._recent:
            self.result["mean_return_last_100"] = sum(self._recent) / len(self._recent)
        progress = ProgressUpdate(self.pending, self.timesteps, self.episodes, self.steps_per_second,
                                  dict(self.result), checkpoint=self._best)
        self._best = None
        self.pending = []
        self._last_flush = now
        return progress

    def checkpoint(self, kind: str, timestep: int, episode: int, eval_return: float | None,
                   tensors: dict[str, np.ndarray], metadata: dict[str, Any]) -> None:
        """Store a checkpoint. A ``best`` one waits for the next flush, like the metrics: a run that keeps
        improving makes one every evaluation, and only the newest of them is kept anyway."""
        payload = write_checkpoint(tensors, metadata)  # serialised now: the tensors may be views

        def new(pending: list[NewEvent]) -> NewCheckpoint:
            return NewCheckpoint(kind, timestep, episode, eval_return, payload, self.keep_last, pending)

        if kind == "best":
            earlier = self._best.pending if self._best is not None else []  # a superseded best keeps its events
            self._best = new(earlier + self.pending)
            self.pending = []
            return
        self._write_best()
        checkpoint = new(self.pending)
        self.pending = []
        self._write(f"saving a {kind} checkpoint", lambda: save_checkpoint(self.db, self.store, self.claim, checkpoint))

    def _write_best(self) -> None:
        if self._best is not None:
            best, self._best = self._best, None
            self._write("saving a best checkpoint", lambda: save_checkpoint(self.db, self.store, self.claim, best))
