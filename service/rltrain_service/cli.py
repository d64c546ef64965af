"""The server's commands: ``serve``, ``worker`` and ``keys``.

They are the console script ``rltrain-service``, and, through the ``rltrain.commands`` entry point, the
SDK's ``rltrain`` command offers them too when this package is installed (the SDK never imports the
service by name: the service depends on the SDK, not the reverse).
"""

from __future__ import annotations

import ipaddress
import logging
import signal
import sys
import threading
from pathlib import Path
from typing import Any

import click
from sqlalchemy import inspect
from sqlalchemy.engine import make_url

from rltrain_service import __version__
from rltrain_service.db.connections import api_process_bound, capacity_warning, worker_process_bound
from rltrain_service.db.engine import Database
from rltrain_service.db.migrate import upgrade_to_head
from rltrain_service.settings import Settings


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def shown_url(url: str) -> str:
    """A database URL fit for a log line: the password masked."""
    return make_url(url).render_as_string(hide_password=True)


def _executor_overrides(executor: str | None, ray_address: str | None) -> dict[str, Any]:
    return {k: v for k, v in {"executor": executor, "ray_address": ray_address}.items() if v is not None}


def _check_ray(settings: Settings) -> None:
    """Exit non-zero, saying why, when the Ray executor is chosen and its cluster does not answer."""
    if settings.executor != "ray":
        return
    from rltrain_service.worker.ray_executor import RayUnavailable, check_address

    try:
        check_address(settings.ray_address)
    except RayUnavailable as exc:
        raise click.ClickException(str(exc)) from None


def serve(host: str | None = None, port: int | None = None, workers: int | None = None,
          api_processes: int | None = None, no_auth: bool = False, executor: str | None = None,
          ray_address: str | None = None) -> None:
    """Upgrade the database, start the worker processes, then run the API until interrupted."""
    from rltrain_service.api.app import create_app
    from rltrain_service.api.processes import ApiProcesses, listening_sockets, uvicorn_config, uvicorn_server
    from rltrain_service.auth import ensure_first_key
    from rltrain_service.worker.processes import WorkerPool

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    overrides: dict[str, Any] = {k: v for k, v in {"host": host, "port": port, "workers": workers,
                                                   "api_processes": api_processes}.items() if v is not None}
    if no_auth:
        overrides["auth"] = False
    settings = Settings(**overrides, **_executor_overrides(executor, ray_address))
    if not settings.auth and not is_loopback(settings.host):
        raise click.ClickException(f"refusing to serve {settings.host} without auth; --no-auth is for loopback only")
    _check_ray(settings)
    upgrade_to_head(settings.resolved_database_url())
    # The Ray executor's one claimer process keeps as many jobs in flight as the cluster has room for.
    claimers = min(settings.workers, 1) if settings.executor == "ray" else settings.workers
    db = Database.for_settings(settings)
    try:
        secret = ensure_first_key(db, settings)
        _warn_of_connections(db, settings.api_processes * api_process_bound(db) + claimers * worker_process_bound(db),
                             f"{settings.api_processes} API process(es) and {claimers} worker(s)")
    finally:
        db.dispose()
    if secret:
        print(f"rltrain: created an API key for user 'default' (shown once, saved to {settings.key_file}, "
              f"mode 0600; the CLI and SDK on this machine find it there):\n\n    {secret}\n", flush=True)
    # More API processes, each on its own socket of the same port (api/processes.py); bound before any
    # worker starts, so that a port in use ends `serve` with nothing left running.
    try:
        listeners = listening_sockets(settings, settings.api_processes) if settings.api_processes > 1 else []
    except OSError as exc:
        raise click.ClickException(f"cannot listen on {settings.host}:{settings.port}: {exc.strerror}") from None
    pool = WorkerPool(settings, claimers)
    if claimers:
        pool.start()
    what = f"the Ray cluster at {settings.ray_address}" if settings.executor == "ray" and claimers else (
        f"{claimers} worker(s)")
    port_shown = listeners[0].getsockname()[1] if listeners else settings.port
    processes = f" in {settings.api_processes} processes" if settings.api_processes > 1 else ""
    print(f"rltrain: API on http://{settings.host}:{port_shown}{processes} (docs at /docs), "
          f"{what}, auth {'on' if settings.auth else 'OFF'}, "
          f"database {shown_url(settings.resolved_database_url())}", flush=True)
    app = create_app(settings, on_job_queued=pool.job_queued)
    server = uvicorn_server(uvicorn_config(app, settings))
    extra = ApiProcesses(settings, listeners[1:], pool.wakeup) if listeners else None
    if extra is not None:
        extra.start()
    # Each worker checkpoints its job and hands it back to the queue: started at the first signal,
    # beside the drain, and waited for before the process exits.
    stopping = threading.Thread(target=pool.stop, name="stop-workers")

    def request_exit(*_: object) -> None:
        if server.should_exit:  # a second signal: stop serving at once (the requeue still finishes)
            server.force_exit = True
        server.should_exit = True
        if extra is not None:
            extra.stop(force=server.force_exit)
        if not stopping.is_alive() and stopping.ident is None:
            stopping.start()

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, request_exit)
    try:
        server.run(sockets=listeners[:1] or None)
    finally:
        if extra is not None:
            extra.stop()
            extra.join()
        if stopping.ident is None:
            stopping.start()
        stopping.join()


def worker(concurrency: int = 1, executor: str | None = None, ray_address: str | None = None) -> None:
    """Run ``concurrency`` worker processes (or, with the Ray executor, one claimer that trains on the
    cluster) against the configured database until interrupted."""
    from rltrain_service.worker.processes import WorkerPool

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    settings = Settings(**_executor_overrides(executor, ray_address))
    _check_ray(settings)
    upgrade_to_head(settings.resolved_database_url())
    stop = threading.Event()
    _stop_on_signals(stop)
    if settings.executor == "ray":
        _ray_claimer(settings, stop)
        return
    if make_url(settings.resolved_database_url()).get_backend_name() == "postgresql":  # SQLite: nothing to count
        db = Database.for_settings(settings)
        try:
            _warn_of_connections(db, concurrency * worker_process_bound(db), f"{concurrency} worker(s)")
        finally:
            db.dispose()
    pool = WorkerPool(settings, concurrency)
    pool.start()
    print(f"rltrain: {concurrency} worker(s) on {shown_url(settings.resolved_database_url())}", flush=True)
    while not stop.wait(0.5):
        pass
    pool.stop()


def _warn_of_connections(db: Database, planned: int, what: str) -> None:
    """Say on stderr when ``planned`` connections could pass what the PostgreSQL server allows."""
    warning = capacity_warning(db, planned, what)
    if warning is not None:
        print(f"rltrain: warning: {warning}", file=sys.stderr, flush=True)


def _stop_on_signals(stop: threading.Event) -> None:
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())


def _ray_claimer(settings: Settings, stop: threading.Event) -> None:
    """The Ray executor's claimer, in this process: it claims, Ray's nodes train."""
    from rltrain_service.settings import load_plugins
    from rltrain_service.worker.ray_executor import RayUnavailable
    from rltrain_service.worker.runner import Worker

    load_plugins(settings)
    try:
        claimer = Worker(settings, stop)
    except RayUnavailable as exc:
        raise click.ClickException(str(exc)) from None
    # Joining the cluster installed Ray's own SIGTERM handler, which ends the process at once: take the
    # signals back, so that a stop hands the running jobs back to the queue first.
    _stop_on_signals(stop)
    print(f"rltrain: claiming for the Ray cluster at {settings.ray_address} from "
          f"{shown_url(settings.resolved_database_url())}", flush=True)
    claimer.run()


class NoDatabase(click.ClickException):
    """``keys`` found no rltrain database where the settings point."""


def existing_database(settings: Settings) -> tuple[Database, str]:
    """The configured database, if it exists and has rltrain's schema, and where it is (for messages);
    ``keys`` never creates one."""
    url = settings.resolved_database_url()
    where = f"{shown_url(url)} (from RLTRAIN_DATABASE_URL)" if settings.database_url else (
        f"{shown_url(url)} (under the data dir {settings.data_dir}; set RLTRAIN_DATA_DIR or RLTRAIN_DATABASE_URL "
        f"to use another)")
    parsed = make_url(url)
    if parsed.get_backend_name() == "sqlite" and not (parsed.database and Path(parsed.database).is_file()):
        raise NoDatabase(f"no rltrain database at {where}; `rltrain serve` creates it on its first start")
    db = Database(url)
    try:
        tables = set(inspect(db.engine).get_table_names())
    except Exception as exc:
        db.dispose()
        raise NoDatabase(f"cannot open the database {where}: {exc}") from None
    if "api_keys" not in tables:
        db.dispose()
        raise NoDatabase(f"{where} is not an rltrain database (no api_keys table); run `rltrain serve` on it first")
    return db, where


def keys(action: str, user: str | None = None, name: str | None = None, key_id: str | None = None) -> None:
    """``keys create / list / revoke`` against the configured database (which must exist)."""
    from rltrain_service.auth import create_key, list_keys, revoke_key

    db, where = existing_database(Settings())
    try:
        click.echo(f"database: {where}", err=True)
        if action == "create":
            row, secret = create_key(db, user or "default", name)
            click.echo(f"{row.id} for user '{row.user}' (shown once, store it safely):\n{secret}")
        elif action == "list":
            for row in list_keys(db):
                state = f"revoked {row.revoked_at:%Y-%m-%d %H:%M}" if row.revoked_at else "active"
                used = f"last used {row.last_used_at:%Y-%m-%d %H:%M}" if row.last_used_at else "never used"
                click.echo(f"{row.id}\t{row.user}\t{row.prefix}...\t{state}\t{used}\t{row.name or ''}")
        else:
            row = revoke_key(db, key_id or "")
            click.echo(f"{row.id} revoked")
    finally:
        db.dispose()


# --- the click commands ----------------------------------------------------------------------------

EXECUTOR_OPTION = click.option(
    "--executor", type=click.Choice(["local", "ray"]), default=None,
    help="Where jobs train: local worker processes (default) or a Ray cluster (RLTRAIN_EXECUTOR).")
RAY_ADDRESS_OPTION = click.option(
    "--ray-address", default=None, metavar="HOST:PORT",
    help="The Ray cluster's head, for --executor ray (RLTRAIN_RAY_ADDRESS).")

@click.command("serve")
@click.option("--host", default=None, help="Interface to bind (default 127.0.0.1).")
@click.option("--port", type=int, default=None, help="Port (default 8000).")
@click.option("--workers", type=click.IntRange(0, 256), default=None, help="Worker processes to start (default 2).")
@click.option("--api-processes", type=click.IntRange(1, 64), default=None,
              help="Processes answering requests on the port (default 1; each uses up to one core).")
@click.option("--no-auth", is_flag=True, help="No API keys (only when binding a loopback address).")
@EXECUTOR_OPTION
@RAY_ADDRESS_OPTION
def serve_command(host: str | None, port: int | None, workers: int | None, api_processes: int | None, no_auth: bool,
                  executor: str | None, ray_address: str | None) -> None:
    """Run migrations, start the API and N worker processes on this machine (or one claimer for a Ray cluster)."""
    serve(host=host, port=port, workers=workers, api_processes=api_processes, no_auth=no_auth, executor=executor,
          ray_address=ray_address)


@click.command("worker")
@click.option("--concurrency", type=click.IntRange(1, 256), default=1, help="Worker processes to run.")
@EXECUTOR_OPTION
@RAY_ADDRESS_OPTION
def worker_command(concurrency: int, executor: str | None, ray_address: str | None) -> None:
    """Run workers only (more capacity, or other machines when the database is PostgreSQL)."""
    worker(concurrency, executor=executor, ray_address=ray_address)


@click.group("keys")
def keys_group() -> None:
    """Manage API keys in the server's database (which must exist: `serve` creates it)."""


def _run_keys(action: str, **kwargs: Any) -> None:
    from rltrain_service.errors import NotFound

    try:
        keys(action, **kwargs)
    except (NotFound, ValueError) as exc:  # an unknown key id, a bad user name: the user's to fix
        raise click.ClickException(str(exc)) from None


@keys_group.command("create")
@click.option("--user", default="default", help="The user the key acts as; jobs belong to users.")
@click.option("--name", default=None, help="A label for the key.")
def keys_create(user: str, name: str | None) -> None:
    """Create a key and print it (once)."""
    _run_keys("create", user=user, name=name)


@keys_group.command("list")
def keys_list() -> None:
    """List keys (ids, users, prefixes; never the secrets)."""
    _run_keys("list")


@keys_group.command("revoke")
@click.argument("key_id")
def keys_revoke(key_id: str) -> None:
    """Revoke a key by id; it stops working at once."""
    _run_keys("revoke", key_id=key_id)


#: What the ``rltrain.commands`` entry point gives the SDK's ``rltrain`` command.
COMMANDS = [serve_command, worker_command, keys_group]


@click.group()
@click.version_option(__version__, prog_name="rltrain-service")
def main() -> None:
    """rltrain-service: the rltrain server (API, workers, API keys)."""


for _command in COMMANDS:
    main.add_command(_command)


if __name__ == "__main__":
    main()
