"""Dependencies the route handlers share."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from rltrain_service.auth import Principal, authenticate, bearer_token
from rltrain_service.db.engine import Database
from rltrain_service.settings import Settings


def get_db(request: Request) -> Database:
    return request.app.state.db


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_principal(request: Request) -> Principal:
    """The caller, from ``Authorization: Bearer <key>``; 401 when auth is on and the key is missing or bad."""
    cached = getattr(request.state, "principal", None)
    if cached is not None:
        return cached
    principal = authenticate(request.app.state.db, request.app.state.settings,
                             bearer_token(request.headers.get("authorization")))
    request.state.principal = principal
    return principal


DatabaseDep = Annotated[Database, Depends(get_db)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
PrincipalDep = Annotated[Principal, Depends(get_principal)]
