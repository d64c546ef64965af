"""Bring a database to the latest schema with Alembic; the schema is never created any other way."""

from __future__ import annotations

from pathlib import Path

from alembic import command
from alembic.config import Config

from rltrain_service.db.engine import prepare_sqlite_file

# The repository's migrations/, linked into the package (and copied into a wheel) as rltrain_service/migrations.
MIGRATIONS_DIR = Path(__file__).resolve().parents[1] / "migrations"


def alembic_config(url: str) -> Config:
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    # ConfigParser interpolation would choke on a '%' in a password.
    config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return config


def upgrade_to_head(url: str) -> None:
    """Apply every migration the database has not seen yet (idempotent)."""
    if not MIGRATIONS_DIR.is_dir():
        raise RuntimeError(f"migrations not found at {MIGRATIONS_DIR}: this install of rltrain-service is incomplete")
    prepare_sqlite_file(url)
    command.upgrade(alembic_config(url), "head")
