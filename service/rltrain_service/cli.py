"""The server side of the ``rltrain`` command: ``serve`` and ``worker`` (the SDK's CLI calls these)."""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import signal
import threading

from rltrain_service.db.migrate import upgrade_to_head
from rltrain_service.settings import Settings


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def serve(host: str | None = None, port: int | None = None, workers: int | None = None,
          no_auth: bool = False) -> None:
    """Upgrade the database, start the worker processes, then run the API until interrupted."""
    import uvicorn

    from rltrain_service.api.app import create_app
    from rltrain_service.auth import ensure_first_key
    from rltrain_service.db.engine import Database
    from rltrain_service.worker.processes import WorkerPool

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    overrides: dict = {k: v for k, v in {"host": host, "port": port, "workers": workers}.items() if v is not None}
    if no_auth:
        overrides["auth"] = False
    settings = Settings(**overrides)
    if not settings.auth and not is_loopback(settings.host):
        raise SystemExit(f"rltrain: refusing to serve {settings.host} without auth; --no-auth is for loopback only")
    upgrade_to_head(settings.resolved_database_url())
    db = Database(settings.resolved_database_url())
    try:
        secret = ensure_first_key(db, settings)
    finally:
        db.dispose()
    if secret:
        print(f"rltrain: created an API key for user 'default' (shown once, saved to {settings.key_file}, "
              f"mode 0600; the CLI and SDK on this machine find it there):\n\n    {secret}\n", flush=True)
    pool = WorkerPool(settings, settings.workers)
    if settings.workers:
        pool.start()
    print(f"rltrain: API on http://{settings.host}:{settings.port} (docs at /docs), "
          f"{settings.workers} worker(s), auth {'on' if settings.auth else 'OFF'}, "
          f"database {settings.resolved_database_url()}", flush=True)
    app = create_app(settings, on_job_queued=pool.job_queued, commits=pool.commits.receiver)
    # Events are small JSON messages: compressing each one for each socket cost the API more CPU than the
    # WebSocket handling itself (docs/benchmarks.md), for a few bytes saved on a local network.
    server = _uvicorn_server(uvicorn.Config(app, host=settings.host, port=settings.port, log_level="warning",
                                            ws_per_message_deflate=settings.ws_compression))

    def request_exit(*_: object) -> None:
        server.should_exit = True

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, request_exit)
    try:
        server.run()
    finally:
        pool.stop()  # each worker checkpoints its job and hands it back to the queue


def _uvicorn_server(config):
    """uvicorn's server without its own signal handling: uvicorn re-raises SIGTERM after shutting down,
    which would kill `serve` before it could stop its workers and exit 0."""
    import uvicorn

    class Server(uvicorn.Server):
        @contextlib.contextmanager
        def capture_signals(self):
            yield

    return Server(config)


def worker(concurrency: int = 1) -> None:
    """Run ``concurrency`` worker processes against the configured database until interrupted."""
    from rltrain_service.worker.processes import WorkerPool

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    settings = Settings()
    upgrade_to_head(settings.resolved_database_url())
    pool = WorkerPool(settings, concurrency)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    pool.start()
    print(f"rltrain: {concurrency} worker(s) on {settings.resolved_database_url()}", flush=True)
    while not stop.wait(0.5):
        pass
    pool.stop()


def keys(action: str, user: str | None = None, name: str | None = None, key_id: str | None = None) -> None:
    """``rltrain keys create / list / revoke`` against the configured database."""
    from rltrain_service.auth import create_key, list_keys, revoke_key
    from rltrain_service.db.engine import Database

    settings = Settings()
    upgrade_to_head(settings.resolved_database_url())
    db = Database(settings.resolved_database_url())
    try:
        if action == "create":
            row, secret = create_key(db, user or "default", name)
            print(f"{row.id} for user '{row.user}' (shown once, store it safely):\n{secret}")
        elif action == "list":
            for row in list_keys(db):
                state = f"revoked {row.revoked_at:%Y-%m-%d %H:%M}" if row.revoked_at else "active"
                used = f"last used {row.last_used_at:%Y-%m-%d %H:%M}" if row.last_used_at else "never used"
                print(f"{row.id}\t{row.user}\t{row.prefix}...\t{state}\t{used}\t{row.name or ''}")
        else:
            row = revoke_key(db, key_id or "")
            print(f"{row.id} revoked")
    finally:
        db.dispose()
