"""Alembic environment: runs migrations on rltrain's own engine (so SQLite gets WAL and BEGIN IMMEDIATE)."""

from __future__ import annotations

from alembic import context

from rltrain_service.db.engine import Database
from rltrain_service.db.models import Base

config = context.config


def _url() -> str:
    url = config.get_main_option("sqlalchemy.url")
    if url:
        return url
    from rltrain_service.settings import Settings

    return Settings().resolved_database_url()


def run_migrations_online() -> None:
    database = Database(_url())
    try:
        with database.engine.connect() as connection:
            if database.is_sqlite:
                # A batch migration recreates a table (copy, drop, rename); with foreign keys on, dropping
                # ``jobs`` would cascade into every job's events and checkpoints. The pragma only takes
                # effect outside a transaction, so it goes straight to the driver before Alembic begins one.
                connection.connection.driver_connection.execute("PRAGMA foreign_keys=OFF")  # type: ignore[union-attr]
            context.configure(
                connection=connection,
                target_metadata=Base.metadata,
                render_as_batch=database.is_sqlite,
            )
            with context.begin_transaction():
                context.run_migrations()
    finally:
        database.dispose()


if context.is_offline_mode():
    context.configure(url=_url(), target_metadata=Base.metadata, literal_binds=True)
    with context.begin_transaction():
        context.run_migrations()
else:
    run_migrations_online()
