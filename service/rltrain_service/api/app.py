"""``create_app(settings)``: the FastAPI application. The engine is built in the lifespan."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Callable, Mapping
from contextlib import asynccontextmanager
from multiprocessing.connection import Connection

from fastapi import APIRouter, Depends, FastAPI

from rltrain_service import __version__
from rltrain_service.api.deps import get_principal
from rltrain_service.api.errors import BodySizeLimit, install_error_handlers
from rltrain_service.api.event_feed import EventFeed
from rltrain_service.api.openapi import COMMON, install_offline_docs, install_openapi, operation_id
from rltrain_service.api.ratelimit import SubmissionLimiter
from rltrain_service.api.routes import catalog, checkpoints, events, jobs
from rltrain_service.commit_signal import watch_commits
from rltrain_service.db.engine import Database
from rltrain_service.schemas import Health
from rltrain_service.settings import Settings, load_plugins

API_PREFIX = "/api/v1"


def create_app(settings: Settings | None = None, on_job_queued: Callable[[], None] | None = None,
               commits: Connection | None = None) -> FastAPI:
    """The API. ``on_job_queued`` is called after a job enters the queue (``serve`` wakes its workers);
    ``commits`` is the receiving end of a ``CommitSignal`` from local workers (their events go out at once)."""
    settings = settings or Settings()
    load_plugins(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        loop = asyncio.get_running_loop()

        def own_commit(last_seqs: Mapping[str, int]) -> None:
            # The API's own writes with events (a cancel of a queued job, say) wake their sockets at once
            # too, not at the next poll. They commit on the thread pool; the feed lives on the loop.
            for job_id, seq in last_seqs.items():
                loop.call_soon_threadsafe(app.state.event_feed.advance, job_id, seq)

        app.state.db = Database(settings.resolved_database_url(), on_commit=own_commit)
        app.state.event_feed = EventFeed(app.state.db, settings.events_poll_interval)
        stop_watching = watch_commits(commits, app.state.event_feed.advance) if commits is not None else None
        try:
            yield
        finally:
            if stop_watching is not None:
                stop_watching()
            await app.state.event_feed.close()
            app.state.db.dispose()

    app = FastAPI(title="rltrain", version=__version__, lifespan=lifespan, docs_url=None, redoc_url=None,
                  generate_unique_id_function=operation_id,
                  description="Submit reinforcement-learning training jobs, follow them live, fetch the policy. "
                              "Live events: `WS /api/v1/jobs/{id}/events?after=SEQ` (docs/architecture.md).")
    app.state.settings = settings
    app.state.on_job_queued = on_job_queued or (lambda: None)
    app.state.submission_limiter = SubmissionLimiter(settings.max_submissions_per_minute)
    install_error_handlers(app)

    # Every HTTP route needs a key (when auth is on). FastAPI's router dependencies do not reach
    # WebSocket routes, so the events socket checks the key itself, before it sends anything.
    api = APIRouter(prefix=API_PREFIX, dependencies=[Depends(get_principal)], responses=COMMON)
    for module in (jobs, checkpoints, catalog):
        api.include_router(module.router)
    app.include_router(api)
    app.include_router(events.router, prefix=API_PREFIX)

    @app.get("/healthz", response_model=Health, tags=["health"])
    def healthz() -> dict:
        return {"status": "ok"}

    install_openapi(app, settings)
    install_offline_docs(app)
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)
    return app
