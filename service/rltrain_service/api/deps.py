"""Dependencies the route handlers share."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from rltrain_service.db.engine import Database
from rltrain_service.settings import Settings


def get_db(request: Request) -> Database:
    return request.app.state.db


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


DatabaseDep = Annotated[Database, Depends(get_db)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
