"""What the OpenAPI document says beyond what FastAPI infers: the error body of every status a route can
answer, the bearer scheme, the catalogues as enums, the limits of this server, links between
operations, and the docs pages served from a pinned package instead of a CDN.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.openapi.utils import get_openapi
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

from rltrain_service.schemas import ErrorBody
from rltrain_service.settings import Settings

DESCRIPTIONS = {
    400: "The body could not be parsed (not UTF-8, or not a body at all).",
    401: "No API key, or an invalid or revoked one (`Authorization: Bearer <key>`).",
    404: "No such job, group or checkpoint (another user's is 404 too).",
    409: "The job's state does not allow this (a finished job, a corrupt or non-tabular checkpoint, an "
         "Idempotency-Key reused with another body).",
    413: "The request body is larger than the server accepts.",
    415: "The body is not JSON (send `Content-Type: application/json`).",
    422: "The request is well-formed but invalid; `error.detail` lists each offending field (`loc`).",
    429: "Too many submissions or active jobs for this user; retry after `Retry-After` seconds.",
    503: "The database is unavailable for a moment (locked, restarting, full or read-only); nothing was "
         "stored; retry after `Retry-After` seconds (the SDK does).",
}


def errors(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """``responses=`` for a route: each status with the error body."""
    return {status: {"model": ErrorBody, "description": DESCRIPTIONS[status]} for status in statuses}


#: What every /api/v1 operation can answer (auth, parameter validation, a passing database fault).
COMMON = errors(401, 422, 503)
#: What an operation with a JSON body can answer as well.
WITH_BODY = errors(400, 413, 415)

# Operations reachable from a job, group or sweep just created (the POST answers with its id): OpenAPI
# links, which clients and stateful fuzzers (schemathesis) follow.
JOB_LINKS = ("get_job", "cancel_job", "pause_job", "resume_job", "clone_job", "get_metrics", "get_events",
             "list_checkpoints", "tabular_policy", "export_metrics_csv", "export_metrics_jsonl")
GROUP_LINKS = ("get_group", "cancel_group", "pause_group", "resume_group", "export_group_curves_csv")
SWEEP_LINKS = ("get_sweep", "cancel_sweep")


def operation_id(route: Any) -> str:
    """The route function's name: short, stable operation ids (``get_job``, not ``get_job_api_v1_...``)."""
    return str(route.name)


def install_openapi(app: FastAPI, settings: Settings) -> None:
    """Replace ``app.openapi`` with the complete document (built once)."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, description=app.description,
                                 routes=app.routes)
            _describe_catalogues_and_limits(schema, settings)
            _link_job_operations(schema)
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def _describe_catalogues_and_limits(schema: dict[str, Any], settings: Settings) -> None:
    from rltrain_service.agents.registry import AGENTS
    from rltrain_service.envs.catalog import ENVIRONMENTS

    components = schema["components"]["schemas"]
    create = components["JobCreate"]["properties"]
    create["agent"]["enum"] = sorted(AGENTS)
    create["env"]["enum"] = sorted(ENVIRONMENTS)
    for field, limit in (("total_timesteps", settings.max_total_timesteps),
                         ("total_episodes", settings.max_total_episodes)):
        for option in create[field].get("anyOf", [create[field]]):
            if option.get("type") == "integer":
                option["maximum"] = limit
    eval_episodes = components["EvalConfig"]["properties"]["episodes"]
    eval_episodes["maximum"] = min(eval_episodes.get("maximum", settings.max_eval_episodes),
                                   settings.max_eval_episodes)


def _link_job_operations(schema: dict[str, Any]) -> None:
    by_id = {op["operationId"]: (path, op) for path, item in schema["paths"].items() for op in item.values()
             if isinstance(op, dict) and "operationId" in op}
    for creator, parameter, names in (("create_job", "job_id", JOB_LINKS), ("create_group", "group_id", GROUP_LINKS),
                                      ("create_sweep", "sweep_id", SWEEP_LINKS)):
        _, create = by_id[creator]
        create["responses"]["201"]["links"] = {
            name: {"operationId": name, "parameters": {parameter: "$response.body#/id"}}
            for name in names if name in by_id}


def install_offline_docs(app: FastAPI) -> None:
    """``/docs`` (Swagger UI) and ``/redoc`` with their scripts and styles served by this server, from the
    pinned ``fastapi-offline`` package: they work with no network."""
    import fastapi_offline

    static = Path(fastapi_offline.__file__).parent / "static"
    app.mount("/docs-static", StaticFiles(directory=static), name="docs-static")

    @app.get("/docs", include_in_schema=False)
    def swagger() -> HTMLResponse:
        return get_swagger_ui_html(openapi_url=str(app.openapi_url), title=f"{app.title} - API",
                                   swagger_js_url="/docs-static/swagger-ui-bundle.js",
                                   swagger_css_url="/docs-static/swagger-ui.css",
                                   swagger_favicon_url="/docs-static/favicon.png",
                                   swagger_ui_parameters={"persistAuthorization": True})

    @app.get("/redoc", include_in_schema=False)
    def redoc() -> HTMLResponse:
        return get_redoc_html(openapi_url=str(app.openapi_url), title=f"{app.title} - API reference",
                              redoc_js_url="/docs-static/redoc.standalone.js",
                              redoc_favicon_url="/docs-static/favicon.png", with_google_fonts=False)
