"""Closes a revoked key's open sockets: one query a second covers every socket the API holds.

HTTP requests check their key each time; a WebSocket checks it once, when it opens, and may then stream
for hours. Each socket opened with a stored key registers here; while any are registered, one task asks
the database every ``interval`` seconds which of their keys are revoked, and wakes those sockets, which
close with 4401.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable

from fastapi.concurrency import run_in_threadpool
from sqlalchemy import select

from rltrain_service.db.engine import Database
from rltrain_service.db.models import ApiKey

log = logging.getLogger("rltrain.api")


class KeyWatch:
    def __init__(self, db: Database, interval: float = 1.0):
        self.db = db
        self.interval = interval
        self._watchers: dict[str, set[Callable[[], None]]] = {}
        self._task: asyncio.Task[None] | None = None

    def watch(self, key_id: str, on_revoked: Callable[[], None]) -> Callable[[], None]:
        """Call ``on_revoked`` once the key is revoked; returns the function that stops watching."""
        self._watchers.setdefault(key_id, set()).add(on_revoked)
        if self._task is None or self._task.done():
            self._task = asyncio.get_running_loop().create_task(self._run())

        def unwatch() -> None:
            callbacks = self._watchers.get(key_id)
            if callbacks is not None:
                callbacks.discard(on_revoked)
                if not callbacks:
                    del self._watchers[key_id]

        return unwatch

    def _revoked(self, key_ids: list[str]) -> list[str]:
        with self.db.read() as session:
            return list(session.scalars(select(ApiKey.id).where(ApiKey.id.in_(key_ids),
                                                                ApiKey.revoked_at.is_not(None))))

    async def _run(self) -> None:
        while self._watchers:
            await asyncio.sleep(self.interval)
            try:
                revoked = await run_in_threadpool(self._revoked, list(self._watchers))
            except Exception:  # the database is away for a moment: ask again at the next tick
                log.warning("could not check for revoked keys", exc_info=True)
                continue
            for key_id in revoked:
                for on_revoked in list(self._watchers.pop(key_id, ())):
                    on_revoked()

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
