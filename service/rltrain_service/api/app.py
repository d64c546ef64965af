"""``create_app(settings)``: the FastAPI application. The engine is built in the lifespan."""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager

from fastapi import APIRouter, Depends, FastAPI, Response

from rltrain_service import __version__
from rltrain_service.api.deps import get_principal, reject_unknown_query_parameters
from rltrain_service.api.errors import RETRY_AFTER_SECONDS, BodySizeLimit, ServerTiming, install_error_handlers
from rltrain_service.api.event_feed import EventFeed
from rltrain_service.api.job_reads import JobReads
from rltrain_service.api.key_watch import KeyWatch
from rltrain_service.api.openapi import COMMON, install_offline_docs, install_openapi, operation_id
from rltrain_service.api.policy_cache import PolicyCache
from rltrain_service.api.routes import catalog, checkpoints, events, exports, groups, jobs, sweeps
from rltrain_service.dashboard import install_dashboard
from rltrain_service.db.engine import Database
from rltrain_service.db.health import check_database
from rltrain_service.event_signal import listener_for
from rltrain_service.schemas import Health
from rltrain_service.settings import Settings, load_plugins
from rltrain_service.sweeps.runner import SweepRunner

API_PREFIX = "/api/v1"


def create_app(settings: Settings | None = None, on_job_queued: Callable[[], None] | None = None) -> FastAPI:
    """The API. ``on_job_queued`` is called after a job enters the queue (``serve`` wakes its workers)."""
    settings = settings or Settings()
    load_plugins(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.db = Database.for_settings(settings)
        app.state.event_feed = EventFeed(app.state.db, settings.events_poll_interval)
        app.state.key_watch = KeyWatch(app.state.db)
        # This lifespan's own runner: a second lifespan of the same app (a test harness's) starts its own.
        sweep_runner = app.state.sweep_runner = SweepRunner(app.state.db, settings, app.state.on_job_queued)
        sweep_runner.start()
        # Whoever commits a job's events (this process, a local worker, one on another machine) says so
        # through the backend's signal; the feed wakes the job's sockets at once (event_signal.py).
        listener = listener_for(settings.resolved_database_url(), app.state.event_feed.advance)
        if listener is not None:
            await listener.start()
        app.state.event_listener = listener
        try:
            yield
        finally:
            if listener is not None:
                await listener.stop()
            await app.state.event_feed.close()
            await app.state.key_watch.close()
            await sweep_runner.close()
            await app.state.db.close_loop_engine()
            app.state.db.dispose()

    app = FastAPI(title="rltrain", version=__version__, lifespan=lifespan, docs_url=None, redoc_url=None,
                  generate_unique_id_function=operation_id,
                  description="Submit reinforcement-learning training jobs, follow them live, fetch the policy. "
                              "Live events: `WS /api/v1/jobs/{id}/events?after=SEQ` (docs/architecture.md).")
    app.state.settings = settings
    app.state.on_job_queued = on_job_queued or (lambda: None)
    app.state.policy_cache = PolicyCache(settings.predict_cache_bytes)
    install_error_handlers(app)

    # Every HTTP route needs a key (when auth is on). FastAPI's router dependencies do not reach
    # WebSocket routes, so the events socket checks the key itself, before it sends anything.
    api = APIRouter(prefix=API_PREFIX, dependencies=[Depends(get_principal), Depends(reject_unknown_query_parameters)],
                    responses=COMMON)
    for module in (jobs, checkpoints, groups, sweeps, exports, catalog):
        api.include_router(module.router)
    app.include_router(api)
    app.include_router(events.router, prefix=API_PREFIX)

    @app.get("/healthz", response_model=Health, tags=["health"],
             responses={503: {"model": Health, "description": "The database cannot be read or written now."}})
    def healthz(response: Response) -> dict:
        """``ok`` when the API can read and write its database; 503 naming the problem when it cannot."""
        health = check_database(app.state.db)
        if not health.ok:
            response.status_code = 503
            response.headers["Retry-After"] = str(RETRY_AFTER_SECONDS)
        return {"status": "ok" if health.ok else "unavailable", "database": health.state, "problem": health.problem,
                "auth": settings.auth}

    install_openapi(app, settings)
    install_offline_docs(app)
    install_dashboard(app)
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(JobReads, prefix=API_PREFIX)  # inside ServerTiming: its answers are timed too
    app.add_middleware(ServerTiming)
    return app
