"""``WS /api/v1/jobs/{id}/events?after=SEQ``: the job's event log, replayed then followed live.

Events come from the database (workers are other processes); one shared poller (``EventFeed``) says
when a job has new ones. Training never waits on a subscriber: workers write events in batches whoever
listens, and each socket reads at its own pace. After the terminal status event the socket closes with
code 1000; so does a socket on a finished job whose events end at or before ``after``, at once.

Close codes that refuse a socket (each with a reason): 4400 a bad query (``after`` not an integer from
0 to the job's last seq), 4401 no valid key, 4404 no such job (or another user's). An open socket whose
key is revoked closes with 4401 within about a second (``key_watch.py``).
"""

from __future__ import annotations

import asyncio
import json
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from fastapi.concurrency import run_in_threadpool
from pydantic_core import to_jsonable_python

from rltrain_service.api.deps import principal_for
from rltrain_service.api.event_feed import EncodedEvent, EventFeed
from rltrain_service.api.inline import read_in_loop
from rltrain_service.auth import bearer_token
from rltrain_service.db.engine import Database
from rltrain_service.errors import NotFound, Unauthorized
from rltrain_service.jobs.events import event_public, events_after
from rltrain_service.jobs.status import JobStatus
from rltrain_service.jobs.store import get_job

router = APIRouter(tags=["events"])

PAGE = 500
CLOSE_BAD_REQUEST = 4400
CLOSE_UNAUTHORIZED = 4401
CLOSE_NOT_FOUND = 4404
MAX_AFTER = 2**62
BEARER_SUBPROTOCOL = "rltrain.bearer"


def _is_terminal_status(event: dict[str, Any]) -> bool:
    return event["type"] == "status" and JobStatus(event["data"]["status"]).is_terminal()


def _encode(event: dict[str, Any]) -> EncodedEvent:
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


class BadQuery(ValueError):
    pass


def _parse_query(websocket: WebSocket) -> tuple[int, bool]:
    """``after`` (an integer from 0) and ``include_superseded`` (a boolean) from the socket's query."""
    raw_after = websocket.query_params.get("after", "0")
    try:
        after = int(raw_after)
    except ValueError:
        raise BadQuery(f"after must be an integer seq, not {raw_after[:40]!r}") from None
    if not 0 <= after <= MAX_AFTER:
        raise BadQuery(f"after must be from 0 to {MAX_AFTER}, not {after}")
    raw_flag = websocket.query_params.get("include_superseded", "false").lower()
    if raw_flag not in ("true", "false", "1", "0"):
        raise BadQuery(f"include_superseded must be true or false, not {raw_flag[:40]!r}")
    return after, raw_flag in ("true", "1")


async def _refuse(websocket: WebSocket, subprotocol: str | None, code: int, reason: str) -> None:
    # Accepted before refusing, so the client reads a close code and a reason rather than a bare
    # handshake failure; nothing else is sent.
    await websocket.accept(subprotocol=subprotocol)
    await websocket.close(code=code, reason=reason[:120])


@router.websocket("/jobs/{job_id}/events")
async def job_events(websocket: WebSocket, job_id: str) -> None:
    db: Database = websocket.app.state.db
    settings = websocket.app.state.settings
    feed: EventFeed = websocket.app.state.event_feed
    key, subprotocol = _presented_key(websocket)
    try:
        principal = await principal_for(db, settings, key)
        job = await read_in_loop(db, get_job, db, job_id, principal.user)
    except Unauthorized as exc:
        return await _refuse(websocket, subprotocol, CLOSE_UNAUTHORIZED, exc.message)
    except NotFound:
        return await _refuse(websocket, subprotocol, CLOSE_NOT_FOUND, "job not found")
    try:
        after, include_superseded = _parse_query(websocket)
    except BadQuery as exc:
        return await _refuse(websocket, subprotocol, CLOSE_BAD_REQUEST, str(exc))
    if after > job.last_seq:
        return await _refuse(websocket, subprotocol, CLOSE_BAD_REQUEST,
                             f"after={after} is past the job's last event (seq {job.last_seq})")
    await websocket.accept(subprotocol=subprotocol)
    if JobStatus(job.status).is_terminal() and after >= job.last_seq:
        await websocket.close(code=1000)  # a finished job with nothing after ``after``: the stream is over
        return
    closed = asyncio.Event()

    async def watch_for_disconnect() -> None:
        try:
            while True:
                await websocket.receive_text()
        except (WebSocketDisconnect, RuntimeError):
            closed.set()

    watcher = asyncio.create_task(watch_for_disconnect())
    revoked = False

    def on_revoked() -> None:
        nonlocal revoked
        revoked = True
        closed.set()

    unwatch = websocket.app.state.key_watch.watch(principal.key_id, on_revoked) if principal.key_id else None
    feed.join(job_id)
    last = after

    def fetch(since: int) -> list[EncodedEvent]:
        with db.read() as session:
            return [_encode(event_public(e)) for e in events_after(session, job_id, since, PAGE,
                                                                    include_superseded=include_superseded)]

    async def page(since: int) -> list[EncodedEvent]:
        if include_superseded:  # a rarer view: not shared with the sockets that read the default one
            return await run_in_threadpool(fetch, since)
        # Sockets of one job at the same position share one read and one encoding of each event.
        return await feed.page(job_id, since, lambda: run_in_threadpool(fetch, since))

    try:
        while not closed.is_set():
            hint = feed.hint(job_id)
            events = await page(last)
            for event in events:
                if closed.is_set():
                    break
                await websocket.send_text(event.text)
                last = event.seq
                if event.terminal:
                    await websocket.close(code=1000)
                    return
            if not events:
                feed.found_nothing_after(job_id, last, hint)
            if len(events) < PAGE:
                await feed.wait_past(job_id, last, closed)
        if revoked:
            await websocket.close(code=CLOSE_UNAUTHORIZED, reason="the API key was revoked")
    except (WebSocketDisconnect, RuntimeError):
        return
    finally:
        watcher.cancel()
        if unwatch is not None:
            unwatch()
        feed.leave(job_id)
