"""``JobReads``: GET /api/v1/jobs/{id}, the API's most frequent request, answered before FastAPI's routing.

Every client polls its jobs, so most requests are this one read. Its own work is small (an inline read
of one row, about 0.2 ms, and its JSON), but through FastAPI it cost about 1.0 ms of the API's CPU: the
middleware stack, the router's match over every route, the dependencies' resolution (the key, the
database, the settings, the query check), the response model's second pass. Answered here it costs
about 0.6 ms (docs/benchmarks.md, twenty-fifth session; the loaded bench of issue 10 did not move
beyond its noise with it: there a GET waits mostly for the other clients' requests).

This middleware answers the one case that succeeds: ``GET /api/v1/jobs/{id}`` with no query string, a
key that authenticates (``deps.principal_for``, the same check) and a job it may read (``store.read_job``,
the same read). Its body is the route's: ``JobPublic``'s JSON of ``views.job_public`` (``serialize``).
Everything else (a bad or missing key, an unknown job, a query parameter, a database fault, the
dashboard's HEAD) goes on to the app untouched, so every refusal and error is the route's own (a refusal
costs its key check and read twice: the GETs that succeed are the ones to make cheap).
``get_job`` in ``routes/jobs.py`` is the plain version, and ``tests/test_job_reads.py`` holds the two
equal (status, headers, body bytes) for every kind of job and caller.

With OpenTelemetry tracing or metrics configured, FastAPI's telemetry middleware records every request;
this one steps aside then, so that no request goes unrecorded.
"""

from __future__ import annotations

import re
from typing import Any

from pydantic import TypeAdapter
from starlette.types import ASGIApp, Receive, Scope, Send

from rltrain_service.api.deps import principal_for
from rltrain_service.api.inline import read_in_loop
from rltrain_service.auth import bearer_token
from rltrain_service.jobs import store
from rltrain_service.jobs.views import job_public
from rltrain_service.schemas import JobPublic

try:
    from fastapi.telemetry._api import _unconfigured as _provider_unconfigured
    from opentelemetry import metrics as _otel_metrics
    from opentelemetry import trace as _otel_trace
except ImportError:  # a FastAPI without telemetry, or one whose check has moved
    _provider_unconfigured = None  # type: ignore[assignment]

#: Turn the fast path off: the tests of the plain route set it (a module flag, not a setting).
PLAIN = False

_JOB_PUBLIC = TypeAdapter(JobPublic)


def serialize(job: dict[str, Any]) -> bytes:
    """The body FastAPI makes of a route's ``JobPublic`` answer: validated, then dumped as JSON."""
    return _JOB_PUBLIC.dump_json(_JOB_PUBLIC.validate_python(job))


def telemetry_configured() -> bool:
    """Whether OpenTelemetry has a tracer or meter provider set (then FastAPI's middleware records requests).
    Where this cannot be told, it says yes: the route then answers every request."""
    if _provider_unconfigured is None:
        return True
    return not (_provider_unconfigured(_otel_trace.get_tracer_provider())
                and _provider_unconfigured(_otel_metrics.get_meter_provider()))


class JobReads:
    """The middleware: a successful ``GET /api/v1/jobs/{id}`` answered here, any other request passed on."""

    def __init__(self, app: ASGIApp, prefix: str):
        self.app = app
        self._path = re.compile(re.escape(prefix) + r"/jobs/([A-Za-z0-9_-]{1,64})")

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if (PLAIN or scope["type"] != "http" or scope["method"] != "GET" or scope["query_string"]
                or scope.get("root_path")):
            return await self.app(scope, receive, send)
        matched = self._path.fullmatch(scope["path"])
        if matched is None:
            return await self.app(scope, receive, send)
        body = await self._answer(scope, matched.group(1))
        if body is None:
            return await self.app(scope, receive, send)
        await send({"type": "http.response.start", "status": 200,
                    "headers": [(b"content-length", str(len(body)).encode()), (b"content-type", b"application/json")]})
        await send({"type": "http.response.body", "body": body})

    async def _answer(self, scope: Scope, job_id: str) -> bytes | None:
        """The response body, or None where the route should answer (it refuses, or something failed)."""
        if telemetry_configured():
            return None
        state = scope["app"].state
        # The first Authorization header, as FastAPI's HTTPBearer reads it (Starlette's ``headers.get``).
        header = next((value for name, value in scope["headers"] if name == b"authorization"), None)
        presented = bearer_token(header.decode("latin-1")) if header is not None else None
        db, settings = state.db, state.settings
        try:
            principal = await principal_for(db, settings, presented)
            job = await read_in_loop(db, store.read_job, db, job_id, principal.user)
            return serialize(job_public(job, settings.stale_after_seconds))
        except Exception:  # noqa: BLE001 - a 401, a 404, a transient fault: the route answers it, in its words
            return None
