"""How many PostgreSQL connections this service may open, against what the server allows.

Each process opens connections lazily, up to its pools' bounds: an API process the main engine's pool
and the event loop's (``Database``), plus the one connection its event listener holds; a worker process
its main engine's pool (its reads and writes run in threads, never in an event loop). Under load every
pool can fill, and a server past its ``max_connections`` refuses the next connection ("too many clients
already"): the API answers 503 and the workers retry, so nothing is lost, but everything slows. ``serve``
and ``worker`` check at start whether the worst case fits what the server has free, and say so when it
does not (``capacity_warning``).
"""

from __future__ import annotations

import logging
from typing import cast

from sqlalchemy import Engine, QueuePool, text
from sqlalchemy.exc import DBAPIError

from rltrain_service.db.engine import Database

log = logging.getLogger("rltrain.db")

#: The API's LISTEN connection (``event_signal.PostgresListener``), outside every pool.
LISTENER_CONNECTIONS = 1

_SERVER_LIMITS = text(
    "SELECT current_setting('max_connections')::int - current_setting('superuser_reserved_connections')::int, "
    "(SELECT count(*) FROM pg_stat_activity WHERE backend_type = 'client backend')")


def pool_bound(engine: Engine) -> int:
    """The most connections ``engine``'s pool opens at once: its size and its overflow."""
    pool = cast(QueuePool, engine.pool)  # PostgreSQL's engines (and the event loop's adapted one) queue
    return pool.size() + pool._max_overflow


def api_process_bound(db: Database) -> int:
    """The most connections one API process opens: every engine's pool and the listener."""
    return sum(pool_bound(engine) for engine in db.engines) + LISTENER_CONNECTIONS


def worker_process_bound(db: Database) -> int:
    """The most connections one worker process opens: its main engine's pool."""
    return pool_bound(db.engine)


def capacity_warning(db: Database, planned: int, what: str) -> str | None:
    """On PostgreSQL, a warning when the ``planned`` connections (``what`` opens them: "2 API processes
    and 4 workers") and those already open (other machines' workers, this server's other clients) could
    pass the server's ``max_connections`` less its superuser reserve; None when they fit, or on SQLite."""
    if db.is_sqlite:
        return None
    try:
        with db.engine.connect() as connection:
            allowed, in_use = connection.execute(_SERVER_LIMITS).one()
    except DBAPIError as exc:  # a server that hides these from this role: no check, rather than no start
        log.info("could not read the server's connection limits: %s", exc.orig)
        return None
    in_use -= 1  # this check's own
    if in_use + planned <= allowed:
        return None
    return (f"{what} may open up to {planned} PostgreSQL connections under load, and {in_use} are open now; "
            f"the server allows {allowed} (max_connections less superuser_reserved_connections). Past that it "
            f"refuses connections and requests get 503 until some close: raise max_connections, run fewer "
            f"API processes or workers against this server, or lower RLTRAIN_DB_POOL_SIZE and "
            f"RLTRAIN_DB_MAX_OVERFLOW")
