"""How long an event loop stalled while a coroutine ran: for the tests of work the API's loop runs itself."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable
from typing import TypeVar

T = TypeVar("T")


async def with_ticker(work: Awaitable[T]) -> tuple[T, float, float]:
    """``await work``; return its result, how long it took, and the loop's longest gap between 10 ms ticks
    meanwhile (a loop blocked by ``work`` shows as a long gap)."""
    gaps: list[float] = []
    stop = asyncio.Event()

    async def ticker() -> None:
        last = time.perf_counter()
        while not stop.is_set():
            await asyncio.sleep(0.01)
            now = time.perf_counter()
            gaps.append(now - last)
            last = now

    ticking = asyncio.create_task(ticker())
    started = time.perf_counter()
    try:
        result = await work
    finally:
        waited = time.perf_counter() - started
        stop.set()
        await ticking
    return result, waited, max(gaps, default=0.0)
