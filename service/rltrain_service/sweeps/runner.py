"""Runs the sweep scheduler inside the API process: a pass over every running sweep each
``RLTRAIN_SWEEP_INTERVAL`` seconds (at once after a sweep is created), in a worker thread.

The API process is the one place passes run: ``serve`` (or one API replica) carries every sweep, and
after a restart it picks the running ones up from the database.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable

from fastapi.concurrency import run_in_threadpool

from rltrain_service.db.engine import Database
from rltrain_service.settings import Settings
from rltrain_service.sweeps.scheduler import advance_all

log = logging.getLogger("rltrain.sweeps")


class SweepRunner:
    def __init__(self, db: Database, settings: Settings, on_job_queued: Callable[[], None]):
        self.db, self.settings, self.on_job_queued = db, settings, on_job_queued
        self._wake = asyncio.Event()
        self._task: asyncio.Task[None] | None = None

    def start(self) -> None:
        if self.settings.run_sweeps:
            self._task = asyncio.get_running_loop().create_task(self._run())

    def wake(self) -> None:
        """Run a pass now (a sweep was created or cancelled)."""
        self._wake.set()

    async def _run(self) -> None:
        while True:
            try:
                await run_in_threadpool(advance_all, self.db, self.settings, self.on_job_queued)
            except Exception:  # the database is away for a moment: the next pass tries again
                log.warning("the sweep pass failed", exc_info=True)
            try:
                await asyncio.wait_for(self._wake.wait(), self.settings.sweep_interval)
            except TimeoutError:
                pass
            self._wake.clear()

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
