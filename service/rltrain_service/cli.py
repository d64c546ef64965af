"""The server side of the ``rltrain`` command: ``serve`` and ``worker`` (the SDK's CLI calls these)."""

from __future__ import annotations

import logging
import signal
import threading

from rltrain_service.db.migrate import upgrade_to_head
from rltrain_service.settings import Settings


def serve(host: str | None = None, port: int | None = None, workers: int | None = None) -> None:
    """Upgrade the database, start the worker processes, then run the API until interrupted."""
    import uvicorn

    from rltrain_service.api.app import create_app
    from rltrain_service.worker.processes import WorkerPool

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    overrides = {k: v for k, v in {"host": host, "port": port, "workers": workers}.items() if v is not None}
    settings = Settings(**overrides)
    upgrade_to_head(settings.resolved_database_url())
    pool = WorkerPool(settings, settings.workers)
    if settings.workers:
        pool.start()
    print(f"rltrain: API on http://{settings.host}:{settings.port} (docs at /docs), "
          f"{settings.workers} worker(s), database {settings.resolved_database_url()}", flush=True)
    try:
        uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_level="warning")
    finally:
        pool.stop()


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
