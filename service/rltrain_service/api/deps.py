"""Dependencies the route handlers share."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from rltrain_service.api.inline import read_in_loop
from rltrain_service.auth import Principal, look_up, note_use, without_database
from rltrain_service.db.engine import Database
from rltrain_service.errors import ValidationFailed
from rltrain_service.settings import Settings

# The dependencies are ``async def`` unless they wait on the database: FastAPI runs each plain ``def``
# dependency in a worker thread of its own, and that hand-off cost more of the API's CPU than the
# request's own work (docs/benchmarks.md, eighth session).


async def get_db(request: Request) -> Database:
    return request.app.state.db


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


# The bearer scheme in the OpenAPI document (Swagger's Authorize button); the check itself is ours, so a
# missing or malformed header gets our 401, not FastAPI's 403.
bearer = HTTPBearer(auto_error=False, scheme_name="apiKey", bearerFormat="rlt_...",
                    description="An API key: `rltrain keys create`, or the one `rltrain serve` saved on first start.")


async def get_principal(request: Request,
                        credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]) -> Principal:
    """The caller, from ``Authorization: Bearer <key>``; 401 when auth is on and the key is missing or bad."""
    cached = getattr(request.state, "principal", None)
    if cached is not None:
        return cached
    presented = credentials.credentials if credentials is not None else None
    principal = await principal_for(request.app.state.db, request.app.state.settings, presented)
    request.state.principal = principal
    return principal


async def principal_for(db: Database, settings: Settings, presented: str | None) -> Principal:
    """``auth.authenticate`` for a request or a socket: auth off and the operator key need no database; a
    stored key is looked up in the event loop where that is cheap (api/inline.py), and its use recorded
    in a thread once a minute."""
    known = without_database(settings, presented)
    if known is not None:
        return known
    principal, unrecorded = await read_in_loop(db, look_up, db, settings, presented)
    if unrecorded is not None:
        await run_in_threadpool(note_use, db, unrecorded)
    return principal


def _route_query_names(route: APIRoute) -> frozenset[str]:
    """The query parameters an operation takes (its own and its dependencies'), worked out once per route
    and kept on the route."""
    names: frozenset[str] | None = getattr(route, "_rltrain_query_names", None)
    if names is None:
        names = frozenset(_query_names(route.dependant))
        route._rltrain_query_names = names  # type: ignore[attr-defined]
    return names


def _query_names(dependant: Dependant) -> set[str]:
    names = {param.alias for param in dependant.query_params}
    for sub in dependant.dependencies:
        names |= _query_names(sub)
    return names


async def reject_unknown_query_parameters(request: Request) -> None:
    """A query parameter the operation does not take is a 422 naming it (a typo such as ``?statuz=``
    would otherwise be ignored in silence, and the answer look right)."""
    route = request.scope.get("route")
    if not isinstance(route, APIRoute):
        return
    known = _route_query_names(route)
    unknown = [name for name in request.query_params if name not in known]
    if unknown:
        accepted = ", ".join(sorted(known)) or "none"
        raise ValidationFailed.at(["query", unknown[0]], f"unknown query parameter (this operation takes: {accepted})")


DatabaseDep = Annotated[Database, Depends(get_db)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
PrincipalDep = Annotated[Principal, Depends(get_principal)]
