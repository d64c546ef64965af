"""The ``rltrain`` command. ``serve`` and ``worker`` need the service package (rltrain-service);
everything else talks to a server over HTTP with the SDK."""

from __future__ import annotations

import json
import sys
from typing import Any

import click
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from rltrain._client import Client
from rltrain._errors import APIError, RLTrainError

console = Console()
err_console = Console(stderr=True)


def _parse_assignments(pairs: tuple[str, ...], option: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep or not key:
            raise click.BadParameter(f"expected key=value, got {pair!r}", param_hint=option)
        try:
            out[key] = json.loads(raw)
        except ValueError:
            out[key] = raw
    return out


def _client(ctx: click.Context) -> Client:
    return Client(ctx.obj.get("api_url"), api_key=ctx.obj.get("api_key"))


def _fail(exc: RLTrainError) -> None:
    if isinstance(exc, APIError):
        err_console.print(f"[red]error[/red] ({exc.status_code} {exc.code}): {exc.message}")
    else:
        err_console.print(f"[red]error[/red]: {exc}")
    sys.exit(2)


@click.group()
@click.option("--api-url", envvar="RLTRAIN_API_URL", default=None, help="Server URL (default http://127.0.0.1:8000).")
@click.option("--api-key", envvar="RLTRAIN_API_KEY", default=None, help="API key to send.")
@click.pass_context
def main(ctx: click.Context, api_url: str | None, api_key: str | None) -> None:
    """rltrain: a reinforcement-learning training service."""
    ctx.obj = {"api_url": api_url, "api_key": api_key}


@main.command()
@click.option("--host", default=None, help="Interface to bind (default 127.0.0.1).")
@click.option("--port", type=int, default=None, help="Port (default 8000).")
@click.option("--workers", type=click.IntRange(0, 256), default=None, help="Worker processes to start (default 2).")
@click.option("--no-auth", is_flag=True, help="No API keys (only when binding a loopback address).")
def serve(host: str | None, port: int | None, workers: int | None, no_auth: bool) -> None:
    """Run migrations, start the API and N worker processes on this machine."""
    try:
        from rltrain_service.cli import serve as run_serve
    except ImportError:
        raise click.ClickException("`serve` needs the service: pip install rltrain-service") from None
    run_serve(host=host, port=port, workers=workers, no_auth=no_auth)


@main.group()
def keys() -> None:
    """Manage API keys (on the server's database; needs the service package)."""


def _keys(*args, **kwargs) -> None:
    try:
        from rltrain_service.cli import keys as run_keys
    except ImportError:
        raise click.ClickException("`keys` needs the service: pip install rltrain-service") from None
    try:
        run_keys(*args, **kwargs)
    except Exception as exc:  # a domain error (unknown key id, bad user name) is the user's to fix
        raise click.ClickException(str(exc)) from None


@keys.command("create")
@click.option("--user", default="default", help="The user the key acts as; jobs belong to users.")
@click.option("--name", default=None, help="A label for the key.")
def keys_create(user: str, name: str | None) -> None:
    """Create a key and print it (once)."""
    _keys("create", user=user, name=name)


@keys.command("list")
def keys_list() -> None:
    """List keys (ids, users, prefixes; never the secrets)."""
    _keys("list")


@keys.command("revoke")
@click.argument("key_id")
def keys_revoke(key_id: str) -> None:
    """Revoke a key by id; it stops working at once."""
    _keys("revoke", key_id=key_id)


@main.command()
@click.option("--concurrency", type=click.IntRange(1, 256), default=1, help="Worker processes to run.")
def worker(concurrency: int) -> None:
    """Run workers only (more capacity, or other machines when the database is PostgreSQL)."""
    try:
        from rltrain_service.cli import worker as run_worker
    except ImportError:
        raise click.ClickException("`worker` needs the service: pip install rltrain-service") from None
    run_worker(concurrency)


@main.command()
@click.argument("agent")
@click.argument("env")
@click.option("--set", "hp", multiple=True, metavar="KEY=VALUE", help="A hyperparameter (value parsed as JSON).")
@click.option("--env-kwarg", "env_kwargs", multiple=True, metavar="KEY=VALUE", help="An environment kwarg.")
@click.option("--timesteps", type=int, default=None, help="total_timesteps.")
@click.option("--episodes", type=int, default=None, help="total_episodes.")
@click.option("--seed", type=int, default=None)
@click.option("--eval-every", type=int, default=None, help="Evaluate every N timesteps.")
@click.option("--eval-episodes", type=int, default=None)
@click.option("--stop-on-eval-return", type=float, default=None, help="Finish early once an evaluation reaches it.")
@click.option("--checkpoint-every", type=int, default=None,
              help="Periodic checkpoint every N timesteps (by default one every 30 s of training).")
@click.option("--name", default=None)
@click.option("--priority", type=int, default=None)
@click.option("--follow", is_flag=True, help="Show live progress until the job ends.")
@click.pass_context
def submit(ctx: click.Context, agent: str, env: str, hp: tuple[str, ...], env_kwargs: tuple[str, ...],
           timesteps: int | None, episodes: int | None, seed: int | None, eval_every: int | None,
           eval_episodes: int | None, stop_on_eval_return: float | None, checkpoint_every: int | None,
           name: str | None, priority: int | None, follow: bool) -> None:
    """Submit a job: rltrain submit dqn CartPole-v1 --timesteps 100000 --follow"""
    fields: dict[str, Any] = {
        "agent": agent, "env": env,
        "hyperparameters": _parse_assignments(hp, "--set"),
        "env_kwargs": _parse_assignments(env_kwargs, "--env-kwarg"),
        "total_timesteps": timesteps, "total_episodes": episodes, "seed": seed,
        "stop_on_eval_return": stop_on_eval_return, "name": name, "priority": priority,
    }
    if eval_every is not None or eval_episodes is not None:
        fields["eval"] = {k: v for k, v in {"every_timesteps": eval_every, "episodes": eval_episodes}.items()
                          if v is not None}
    if checkpoint_every is not None:
        fields["checkpoint"] = {"every_timesteps": checkpoint_every}
    client = _client(ctx)
    try:
        job = client.submit(**fields)
        console.print(f"submitted [bold]{job.id}[/bold] ({job.agent} on {job.env}, seed {job.seed})")
        if follow:
            sys.exit(_follow(client, job.id, job.total_timesteps, job.total_episodes))
    except RLTrainError as exc:
        _fail(exc)


def _follow(client: Client, job_id: str, total_timesteps: int | None, total_episodes: int | None) -> int:
    by_timesteps = total_timesteps is not None
    total = total_timesteps if by_timesteps else total_episodes
    last_return = last_eval = None
    status = "queued"
    columns = [TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed:,.0f}/{task.total:,.0f}"),
               TimeElapsedColumn(), TimeRemainingColumn()]

    def describe() -> str:
        parts = [status]
        if last_return is not None:
            parts.append(f"return {last_return:.1f}")
        if last_eval is not None:
            parts.append(f"eval {last_eval:.1f}")
        return " | ".join(parts)

    with Progress(*columns, console=console, transient=False) as progress:
        task = progress.add_task(describe(), total=total)
        for event in client.events(job_id):
            data = event.data
            if event.type == "status":
                status = data["status"]
                if data.get("error"):
                    progress.console.print(f"[red]{data['error']['code']}[/red]: {data['error']['message']}")
            elif event.type == "metric":
                if data["kind"] == "episode":
                    last_return = data["values"]["return"]
                elif data["kind"] == "eval":
                    last_eval = data["values"]["eval_return_mean"]
                    progress.console.print(f"eval at {data['timestep']:,}: {last_eval:.1f}")
                progress.update(task, completed=data["timestep"] if by_timesteps else data["episode"])
            elif event.type == "log":
                progress.console.print(f"[dim]{data.get('level')}: {data.get('message')}[/dim]")
            progress.update(task, description=describe())
    job = client.get(job_id)
    console.print(f"{job.id} {job.status}: best eval {job.result.best_eval_return}, solved {job.result.solved}")
    return 0 if job.status == "succeeded" else 1


@main.command()
@click.argument("job_id")
@click.option("--json", "as_json", is_flag=True, help="Print the raw JobPublic.")
@click.pass_context
def status(ctx: click.Context, job_id: str, as_json: bool) -> None:
    """Show one job."""
    try:
        job = _client(ctx).get(job_id)
    except RLTrainError as exc:
        _fail(exc)
    if as_json:
        console.print_json(job.model_dump_json())
        return
    p, r = job.progress, job.result
    console.print(f"[bold]{job.id}[/bold] {job.status}  {job.agent} on {job.env}  seed {job.seed}  "
                  f"attempts {job.attempts}")
    console.print(f"progress {p.fraction:.0%}: {p.timesteps:,} steps, {p.episodes:,} episodes"
                  + (f", {p.steps_per_second:,.0f} steps/s" if p.steps_per_second else ""))
    console.print(f"eval last {r.last_eval_return} best {r.best_eval_return} solved {r.solved}; "
                  f"mean return (last 100) {r.mean_return_last_100}")
    if job.error:
        console.print(f"[red]{job.error.code}[/red]: {job.error.message}")


@main.command(name="list")
@click.option("--status", "status_", default=None)
@click.option("--agent", default=None)
@click.option("--env", default=None)
@click.option("--limit", type=int, default=20)
@click.pass_context
def list_(ctx: click.Context, status_: str | None, agent: str | None, env: str | None, limit: int) -> None:
    """List jobs, newest first."""
    try:
        page = _client(ctx).list(status=status_, agent=agent, env=env, limit=limit)
    except RLTrainError as exc:
        _fail(exc)
    table = Table("id", "status", "agent", "env", "progress", "best eval", "created")
    for job in page.data:
        best = job.result.best_eval_return
        table.add_row(job.id, job.status, job.agent, job.env, f"{job.progress.fraction:.0%}",
                      "" if best is None else f"{best:.1f}", job.created_at.strftime("%Y-%m-%d %H:%M:%S"))
    console.print(table)


@main.command()
@click.argument("job_id")
@click.pass_context
def cancel(ctx: click.Context, job_id: str) -> None:
    """Cancel a job."""
    try:
        job = _client(ctx).cancel(job_id)
    except RLTrainError as exc:
        _fail(exc)
    console.print(f"{job.id}: {'cancel requested' if job.status == 'running' else job.status}")


@main.command()
@click.argument("job_id")
@click.option("--follow", is_flag=True, help="Keep streaming until the job ends.")
@click.pass_context
def logs(ctx: click.Context, job_id: str, follow: bool) -> None:
    """Print a job's events (status changes, metrics, checkpoints, log lines) as JSON lines."""
    client = _client(ctx)
    try:
        if follow:
            for event in client.events(job_id):
                click.echo(event.model_dump_json())
        else:
            for metric in client.metrics(job_id):
                click.echo(metric.model_dump_json())
    except RLTrainError as exc:
        _fail(exc)


@main.command()
@click.argument("job_id")
@click.option("--checkpoint", default="best", help="best, latest or a checkpoint id.")
@click.option("-o", "--output", default=None, help="File to write (default <job>-<checkpoint>.safetensors).")
@click.pass_context
def download(ctx: click.Context, job_id: str, checkpoint: str, output: str | None) -> None:
    """Download a checkpoint file."""
    path = output or f"{job_id}-{checkpoint}.safetensors"
    try:
        payload = _client(ctx).download_checkpoint(job_id, checkpoint, path)
    except RLTrainError as exc:
        _fail(exc)
    console.print(f"wrote {path} ({len(payload):,} bytes)")


if __name__ == "__main__":
    main()
