"""``WS /api/v1/jobs/{id}/events?after=SEQ``: the job's event log, replayed then followed live.

Events come from the database (workers are other processes); one shared poller (``EventFeed``) says
when a job has new ones. Training never waits on a subscriber: workers write events in batches whoever
listens, and each socket reads at its own pace. After the terminal status event the socket closes with
code 1000.
"""

from __future__ import annotations

import asyncio
import json
from typing import Annotated

from fastapi import APIRouter, Query, WebSocket, WebSocketDisconnect
from fastapi.concurrency import run_in_threadpool
from pydantic_core import to_jsonable_python

from rltrain_service.api.event_feed import EncodedEvent, EventFeed
from rltrain_service.auth import authenticate, bearer_token
from rltrain_service.db.engine import Database
from rltrain_service.errors import NotFound, Unauthorized
from rltrain_service.jobs.events import event_public, events_after
from rltrain_service.jobs.status import JobStatus
from rltrain_service.jobs.store import get_job

router = APIRouter(tags=["events"])

PAGE = 500
CLOSE_UNAUTHORIZED = 4401
CLOSE_NOT_FOUND = 4404
BEARER_SUBPROTOCOL = "rltrain.bearer"


def _is_terminal_status(event: dict) -> bool:
    return event["type"] == "status" and JobStatus(event["data"]["status"]).is_terminal()


def _encode(event: dict) -> EncodedEvent:
    text = json.dumps(to_jsonable_python(event), separators=(",", ":"), ensure_ascii=False)
    return EncodedEvent(event["seq"], _is_terminal_status(event), text)


def _presented_key(websocket: WebSocket) -> tuple[str | None, str | None]:
    """The key from ``Authorization: Bearer``, or, for browsers (which cannot set headers on a
    WebSocket), from the subprotocols ``rltrain.bearer, <key>``; and the subprotocol to accept."""
    key = bearer_token(websocket.headers.get("authorization"))
    offered = list(websocket.scope.get("subprotocols") or [])
    if len(offered) >= 2 and offered[0] == BEARER_SUBPROTOCOL:
        return key or offered[1], BEARER_SUBPROTOCOL
    return key, None


@router.websocket("/jobs/{job_id}/events")
async def job_events(websocket: WebSocket, job_id: str, after: Annotated[int, Query(ge=0, le=2**62)] = 0) -> None:
    db: Database = websocket.app.state.db
    settings = websocket.app.state.settings
    feed: EventFeed = websocket.app.state.event_feed
    key, subprotocol = _presented_key(websocket)
    # Accept before refusing, so the client reads a close code rather than a bare handshake failure;
    # nothing is sent before the key and the job have been checked.
    try:
        principal = await run_in_threadpool(authenticate, db, settings, key)
        await run_in_threadpool(get_job, db, job_id, principal.user)
    except Unauthorized as exc:
        await websocket.accept(subprotocol=subprotocol)
        await websocket.close(code=CLOSE_UNAUTHORIZED, reason=exc.message[:120])
        return
    except NotFound:
        await websocket.accept(subprotocol=subprotocol)
        await websocket.close(code=CLOSE_NOT_FOUND, reason="job not found")
        return
    await websocket.accept(subprotocol=subprotocol)
    closed = asyncio.Event()

    async def watch_for_disconnect() -> None:
        try:
            while True:
                await websocket.receive_text()
        except (WebSocketDisconnect, RuntimeError):
            closed.set()

    watcher = asyncio.create_task(watch_for_disconnect())
    feed.join(job_id)
    last = max(after, 0)

    def fetch(since: int) -> list[EncodedEvent]:
        with db.read() as session:
            return [_encode(event_public(e)) for e in events_after(session, job_id, since, PAGE)]

    try:
        while not closed.is_set():
            # Sockets of one job at the same position share one read and one encoding of each event.
            events = await feed.page(job_id, last, lambda since=last: run_in_threadpool(fetch, since))
            for event in events:
                await websocket.send_text(event.text)
                last = event.seq
                if event.terminal:
                    await websocket.close(code=1000)
                    return
            if len(events) < PAGE:
                await feed.wait_past(job_id, last, closed)
    except (WebSocketDisconnect, RuntimeError):
        return
    finally:
        watcher.cancel()
        feed.leave(job_id)
