"""The ``rltrain`` command: talks to a server over HTTP with the SDK.

The server's own commands (``serve``, ``worker``, ``keys``) come from the service package through the
``rltrain.commands`` entry point when it is installed; the SDK never imports the service.
"""

from __future__ import annotations

import json
import sys
from importlib.metadata import entry_points
from typing import Any, NoReturn

import click
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from rltrain import __version__
from rltrain._client import Client
from rltrain._errors import APIError, RLTrainError

SERVER_COMMANDS = ("serve", "worker", "keys")

# How the submit command's flags are named in the API's JobCreate, for its error messages.
SUBMIT_FLAGS = {
    "total_timesteps": "--timesteps", "total_episodes": "--episodes", "seed": "--seed",
    "eval.every_timesteps": "--eval-every", "eval.episodes": "--eval-episodes",
    "stop_on_eval_return": "--stop-on-eval-return", "checkpoint.every_timesteps": "--checkpoint-every",
    "name": "--name", "priority": "--priority", "time_limit_seconds": "--time-limit", "tags": "--tag",
}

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


def _fail(exc: RLTrainError, flags: dict[str, str] | None = None) -> NoReturn:
    """Print the error (naming this command's flags where the API named its fields) and exit 2."""
    if isinstance(exc, APIError):
        message = exc.message
        if flags:
            message = "; ".join(_as_flags(part, flags) for part in message.split("; "))
        text = f"({exc.status_code} {exc.code}): {message}"
    else:
        text = f": {exc}"
    err_console.print("[red]error[/red]", end="")
    err_console.print(text, markup=False, highlight=False)  # the server's text, never read as markup
    sys.exit(2)


def _as_flags(part: str, flags: dict[str, str]) -> str:
    """``total_timesteps: give ...`` -> ``--timesteps: give ...`` (and field names inside the text)."""
    where, sep, text = part.partition(": ")
    for field, flag in sorted(flags.items(), key=lambda kv: -len(kv[0])):
        text = text.replace(field, flag)
    if where.startswith("hyperparameters."):
        where = f"--set {where.removeprefix('hyperparameters.')}"
    elif where.startswith("env_kwargs."):
        where = f"--env-kwarg {where.removeprefix('env_kwargs.')}"
    else:
        where = flags.get(where, where)
    return f"{where}{sep}{text}"


class RLTrainGroup(click.Group):
    """The SDK's commands, plus the server's when the service package provides them."""

    def _server_commands(self) -> dict[str, click.Command]:
        commands: dict[str, click.Command] = {}
        for entry in entry_points(group="rltrain.commands"):
            for command in entry.load():
                if command.name:
                    commands[command.name] = command
        return commands

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted({*super().list_commands(ctx), *self._server_commands()})

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        command = super().get_command(ctx, cmd_name) or self._server_commands().get(cmd_name)
        if command is None and cmd_name in SERVER_COMMANDS:
            raise click.UsageError(f"`rltrain {cmd_name}` is a server command; it comes with the service: "
                                   f"pip install rltrain-service")
        return command


@click.group(cls=RLTrainGroup)
@click.version_option(__version__, prog_name="rltrain")
@click.option("--api-url", envvar="RLTRAIN_API_URL", default=None, help="Server URL (default http://127.0.0.1:8000).")
@click.option("--api-key", envvar="RLTRAIN_API_KEY", default=None,
              help="API key to send (default: RLTRAIN_API_KEY, then the local server's key file).")
@click.pass_context
def main(ctx: click.Context, api_url: str | None, api_key: str | None) -> None:
    """rltrain: a reinforcement-learning training service."""
    ctx.obj = {"api_url": api_url, "api_key": api_key}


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
@click.option("--tag", "tags", multiple=True, help="A tag (repeat for more).")
@click.option("--priority", type=int, default=None)
@click.option("--time-limit", type=float, default=None, help="Fail the job after this many seconds of training.")
@click.option("--follow", is_flag=True, help="Show live progress until the job ends.")
@click.pass_context
def submit(ctx: click.Context, agent: str, env: str, hp: tuple[str, ...], env_kwargs: tuple[str, ...],
           timesteps: int | None, episodes: int | None, seed: int | None, eval_every: int | None,
           eval_episodes: int | None, stop_on_eval_return: float | None, checkpoint_every: int | None,
           name: str | None, tags: tuple[str, ...], priority: int | None, time_limit: float | None,
           follow: bool) -> None:
    """Submit a job: rltrain submit dqn CartPole-v1 --timesteps 100000 --follow"""
    if timesteps is None and episodes is None:
        raise click.UsageError("give --timesteps or --episodes (or both): how long the job trains")
    fields: dict[str, Any] = {
        "agent": agent, "env": env,
        "hyperparameters": _parse_assignments(hp, "--set"),
        "env_kwargs": _parse_assignments(env_kwargs, "--env-kwarg"),
        "total_timesteps": timesteps, "total_episodes": episodes, "seed": seed,
        "stop_on_eval_return": stop_on_eval_return, "name": name, "priority": priority,
        "time_limit_seconds": time_limit, "tags": list(tags) or None,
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
        _fail(exc, SUBMIT_FLAGS)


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
    if job.stale_since:
        console.print(f"[yellow]its worker has not heartbeated since {job.stale_since:%Y-%m-%d %H:%M:%S} UTC[/yellow]: "
                      "the job goes back to the queue when its lease ends (a cancel lands at once)")
    resume = job.last_resume
    if resume is not None:
        skipped = f", {resume.corrupt_skipped} corrupt checkpoint(s) skipped" if resume.corrupt_skipped else ""
        where = ("started over from timestep 0" if resume.started_over
                 else f"resumed from checkpoint {resume.checkpoint_id} at timestep {resume.timestep:,}")
        console.print(f"attempt {resume.attempt} {where}{skipped}")
    if job.error:
        console.print(f"[red]{job.error.code}[/red]: {job.error.message}")


@main.command(name="list")
@click.option("--status", "status_", default=None)
@click.option("--agent", default=None)
@click.option("--env", default=None)
@click.option("--limit", type=int, default=20)
@click.option("--json", "as_json", is_flag=True, help="Print the page of jobs as JSON (for scripts).")
@click.pass_context
def list_(ctx: click.Context, status_: str | None, agent: str | None, env: str | None, limit: int,
          as_json: bool) -> None:
    """List jobs, newest first. Ids are never shortened: on a terminal a table, piped one tab-separated
    line per job."""
    try:
        page = _client(ctx).list_jobs(status=status_, agent=agent, env=env, limit=limit)
    except RLTrainError as exc:
        _fail(exc)
    if as_json:
        click.echo(page.model_dump_json())
        return
    rows = []
    for job in page.data:
        best = job.result.best_eval_return
        rows.append((job.id, job.status, job.agent, job.env, f"{job.progress.fraction:.0%}",
                     "" if best is None else f"{best:.1f}", job.created_at.strftime("%Y-%m-%d %H:%M:%S")))
    if not console.is_terminal:
        for row in rows:
            click.echo("\t".join(row))
        return
    table = Table()
    table.add_column("id", no_wrap=True, min_width=max((len(row[0]) for row in rows), default=2))
    for header in ("status", "agent", "env", "progress", "best eval", "created"):
        table.add_column(header, overflow="fold")
    for row in rows:
        table.add_row(*row)
    console.print(table)


def _act(ctx: click.Context, job_id: str, what: str) -> None:
    client = _client(ctx)
    try:
        job = {"cancel": client.cancel, "pause": client.pause, "resume": client.resume}[what](job_id)
    except RLTrainError as exc:
        _fail(exc)
    asked = {"cancel": "cancel requested", "pause": "pause requested"}
    shown = asked[what] if job.status == "running" and what in asked else job.status
    if what == "resume" and job.status == "running":
        shown = "running (the pause was called off)"
    console.print(f"{job.id}: {shown}")


@main.command()
@click.argument("job_id")
@click.pass_context
def cancel(ctx: click.Context, job_id: str) -> None:
    """Cancel a job: a queued or paused one at once, a running one within about a second."""
    _act(ctx, job_id, "cancel")


@main.command()
@click.argument("job_id")
@click.pass_context
def pause(ctx: click.Context, job_id: str) -> None:
    """Pause a job: a running one checkpoints and stops; `rltrain resume` continues it."""
    _act(ctx, job_id, "pause")


@main.command()
@click.argument("job_id")
@click.pass_context
def resume(ctx: click.Context, job_id: str) -> None:
    """Queue a paused job again; it continues from its checkpoint."""
    _act(ctx, job_id, "resume")


@main.command()
@click.argument("job_id")
@click.option("--follow", is_flag=True, help="Keep streaming until the job ends.")
@click.option("--after", type=click.IntRange(0), default=0, help="Only the events after this seq.")
@click.pass_context
def logs(ctx: click.Context, job_id: str, follow: bool, after: int) -> None:
    """Print a job's events (status changes, metrics, checkpoints, log lines) as JSON lines, one Event
    each: what is stored so far, or with --follow everything until the job ends."""
    client = _client(ctx)
    try:
        events = client.events(job_id, after) if follow else client.stored_events(job_id, after=after)
        for event in events:
            click.echo(event.model_dump_json())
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
