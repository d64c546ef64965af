"""The ``rltrain`` command: talks to a server over HTTP with the SDK.

The server's own commands (``serve``, ``worker``, ``keys``) come from the service package through the
``rltrain.commands`` entry point when it is installed; the SDK never imports the service.
"""

from __future__ import annotations

import json
import sys
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, NoReturn

import click
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from rltrain import __version__
from rltrain._client import Client
from rltrain._errors import APIError, RLTrainError
from rltrain._models import Group, Sweep

SERVER_COMMANDS = ("serve", "worker", "keys")

# How the submit command's flags are named in the API's JobCreate, for its error messages.
SUBMIT_FLAGS = {
    "total_timesteps": "--timesteps", "total_episodes": "--episodes", "seed": "--seed",
    "eval.every_timesteps": "--eval-every", "eval.episodes": "--eval-episodes",
    "stop_on_eval_return": "--stop-on-eval-return", "checkpoint.every_timesteps": "--checkpoint-every",
    "name": "--name", "priority": "--priority", "time_limit_seconds": "--time-limit", "tags": "--tag",
    "resources.num_cpus": "--cpus", "resources.num_gpus": "--gpus", "resources.memory": "--memory",
    "device": "--device",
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


def _job_options(command: Any) -> Any:
    """The options of a job spec, shared by ``submit`` and ``group submit``."""
    options = [
        click.argument("agent"),
        click.argument("env"),
        click.option("--set", "hp", multiple=True, metavar="KEY=VALUE",
                     help="A hyperparameter (value parsed as JSON)."),
        click.option("--env-kwarg", "env_kwargs", multiple=True, metavar="KEY=VALUE", help="An environment kwarg."),
        click.option("--timesteps", type=int, default=None, help="total_timesteps."),
        click.option("--episodes", type=int, default=None, help="total_episodes."),
        click.option("--eval-every", type=int, default=None, help="Evaluate every N timesteps."),
        click.option("--eval-episodes", type=int, default=None),
        click.option("--stop-on-eval-return", type=float, default=None,
                     help="Finish early once an evaluation reaches it."),
        click.option("--checkpoint-every", type=int, default=None,
                     help="Periodic checkpoint every N timesteps (by default one every 30 s of training)."),
        click.option("--name", default=None),
        click.option("--tag", "tags", multiple=True, help="A tag (repeat for more)."),
        click.option("--priority", type=int, default=None),
        click.option("--time-limit", type=float, default=None,
                     help="Fail the job after this many seconds of training."),
        click.option("--cpus", type=float, default=None, help="resources.num_cpus (default 1)."),
        click.option("--gpus", type=float, default=None, help="resources.num_gpus (fractions allowed; default 0)."),
        click.option("--memory", type=int, default=None, help="resources.memory in bytes (default: the estimate)."),
        click.option("--device", default=None,
                     help="auto | cpu | cuda | cuda:N (default auto: a GPU when --gpus asks for one and the worker "
                          "has it; cuda needs --gpus)."),
    ]
    for option in reversed(options):
        command = option(command)
    return command


def _job_fields(agent: str, env: str, hp: tuple[str, ...], env_kwargs: tuple[str, ...], timesteps: int | None,
                episodes: int | None, eval_every: int | None, eval_episodes: int | None,
                stop_on_eval_return: float | None, checkpoint_every: int | None, name: str | None,
                tags: tuple[str, ...], priority: int | None, time_limit: float | None, cpus: float | None = None,
                gpus: float | None = None, memory: int | None = None, device: str | None = None) -> dict[str, Any]:
    """The SDK's job fields from the options of ``_job_options``."""
    if timesteps is None and episodes is None:
        raise click.UsageError("give --timesteps or --episodes (or both): how long the job trains")
    fields: dict[str, Any] = {
        "agent": agent, "env": env,
        "hyperparameters": _parse_assignments(hp, "--set"),
        "env_kwargs": _parse_assignments(env_kwargs, "--env-kwarg"),
        "total_timesteps": timesteps, "total_episodes": episodes,
        "stop_on_eval_return": stop_on_eval_return, "name": name, "priority": priority,
        "time_limit_seconds": time_limit, "tags": list(tags) or None,
    }
    if eval_every is not None or eval_episodes is not None:
        fields["eval"] = {k: v for k, v in {"every_timesteps": eval_every, "episodes": eval_episodes}.items()
                          if v is not None}
    if checkpoint_every is not None:
        fields["checkpoint"] = {"every_timesteps": checkpoint_every}
    resources = {k: v for k, v in {"num_cpus": cpus, "num_gpus": gpus, "memory": memory}.items() if v is not None}
    if resources:
        fields["resources"] = resources
    if device is not None:
        fields["device"] = device
    return fields


@main.command()
@_job_options
@click.option("--seed", type=int, default=None)
@click.option("--follow", is_flag=True, help="Show live progress until the job ends.")
@click.pass_context
def submit(ctx: click.Context, seed: int | None, follow: bool, **options: Any) -> None:
    """Submit a job: rltrain submit dqn CartPole-v1 --timesteps 100000 --follow"""
    fields = {**_job_fields(**options), "seed": seed}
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
    if job.queued_reason:
        console.print(f"[yellow]waiting[/yellow]: {job.queued_reason}")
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


@main.command()
@click.argument("job_id")
@click.option("--format", "fmt", type=click.Choice(["csv", "jsonl", "tensorboard", "onnx"]), default="csv",
              show_default=True, help="The metrics (csv, jsonl, tensorboard), or the policy (onnx).")
@click.option("--kind", type=click.Choice(["episode", "train", "eval"]), default=None,
              help="Only metrics of this kind (csv, jsonl).")
@click.option("--checkpoint", default="best", show_default=True, help="The policy's checkpoint (onnx).")
@click.option("-o", "--output", default=None,
              help="File to write (default <job>-metrics.csv / .jsonl, <job>-tensorboard.tar.gz, <job>-<ckpt>.onnx).")
@click.pass_context
def export(ctx: click.Context, job_id: str, fmt: str, kind: str | None, checkpoint: str, output: str | None) -> None:
    """Export a job's metrics (CSV, JSON lines, TensorBoard event files in a .tar.gz) or its policy (ONNX)."""
    client = _client(ctx)
    try:
        if fmt == "onnx":
            path = output or f"{job_id}-{checkpoint}.onnx"
            payload = client.export_onnx(job_id, checkpoint, path)
        elif fmt == "tensorboard":
            path = output or f"{job_id}-tensorboard.tar.gz"
            payload = client.export_tensorboard(job_id, path)
        else:
            path = output or f"{job_id}-metrics.{fmt}"
            payload = client.export_metrics(job_id, path, format=fmt, kind=kind)
    except RLTrainError as exc:
        _fail(exc)
    console.print(f"wrote {path} ({len(payload):,} bytes)")


@main.command()
@click.argument("job_id")
@click.option("--set", "hp", multiple=True, metavar="KEY=VALUE", help="A hyperparameter to change (JSON value).")
@click.option("--seed", type=int, default=None, help="Another seed (default: the original's).")
@click.option("--timesteps", type=int, default=None, help="Another total_timesteps.")
@click.option("--episodes", type=int, default=None, help="Another total_episodes.")
@click.option("--name", default=None)
@click.option("--follow", is_flag=True, help="Show live progress until the clone ends.")
@click.pass_context
def clone(ctx: click.Context, job_id: str, hp: tuple[str, ...], seed: int | None, timesteps: int | None,
          episodes: int | None, name: str | None, follow: bool) -> None:
    """Submit a copy of a job, with changes: rltrain clone job_... --set learning_rate=0.001"""
    given = {"seed": seed, "total_timesteps": timesteps, "total_episodes": episodes, "name": name}
    overrides: dict[str, Any] = {k: v for k, v in given.items() if v is not None}
    if hp:
        overrides["hyperparameters"] = _parse_assignments(hp, "--set")
    client = _client(ctx)
    try:
        job = client.clone(job_id, **overrides)
        console.print(f"submitted [bold]{job.id}[/bold] (a clone of {job_id}, seed {job.seed})")
        if follow:
            sys.exit(_follow(client, job.id, job.total_timesteps, job.total_episodes))
    except RLTrainError as exc:
        _fail(exc, SUBMIT_FLAGS)


@main.group(name="group")
def group_() -> None:
    """Groups: one job spec trained once per seed, with statistics over the seeds."""


def _seed_list(seeds: str | None, n_seeds: int | None) -> tuple[list[int] | None, int | None]:
    if (seeds is None) == (n_seeds is None):
        raise click.UsageError("give --seeds 0,1,2 or --n-seeds N")
    if seeds is None:
        return None, n_seeds
    try:
        return [int(part) for part in seeds.split(",") if part.strip()], None
    except ValueError:
        raise click.BadParameter(f"expected seeds like 0,1,2, got {seeds!r}", param_hint="--seeds") from None


@group_.command(name="submit")
@_job_options
@click.option("--seeds", default=None, help="Comma-separated seeds, one job each: 0,1,2.")
@click.option("--n-seeds", type=click.IntRange(1), default=None, help="Instead of --seeds: seeds 0 to N-1.")
@click.option("--pack", type=click.IntRange(1), default=1, show_default=True,
              help="Train up to this many seeds together in one worker process, as one batched model (PPO).")
@click.option("--wait", "wait_", is_flag=True, help="Wait until every seed has finished, then show the group.")
@click.pass_context
def group_submit(ctx: click.Context, seeds: str | None, n_seeds: int | None, pack: int, wait_: bool,
                 **options: Any) -> None:
    """Submit a group: rltrain group submit ppo CartPole-v1 --timesteps 50000 --n-seeds 5 --wait"""
    seed_list, count = _seed_list(seeds, n_seeds)
    client = _client(ctx)
    try:
        group = client.submit_group(seeds=seed_list, n_seeds=count, pack=pack, **_job_fields(**options))
        console.print(f"submitted group [bold]{group.id}[/bold]: {len(group.job_ids)} jobs, seeds "
                      f"{', '.join(map(str, group.seeds))}")
        if wait_:
            group = client.wait_group(group.id, timeout=7 * 86400)
            _print_group(group)
            sys.exit(0 if group.status.get("succeeded") == len(group.job_ids) else 1)
    except RLTrainError as exc:
        _fail(exc, {**SUBMIT_FLAGS, "n_seeds": "--n-seeds", "seeds": "--seeds", "pack": "--pack"})


def _print_group(group: Group) -> None:
    counts = ", ".join(f"{n} {status}" for status, n in group.status.items() if n)
    console.print(f"[bold]{group.id}[/bold] {group.state}  {group.job['agent']} on {group.job['env']}  "
                  f"{len(group.seeds)} seeds: {counts}")
    final = group.final
    if final is None:
        return
    table = Table()
    for header in ("seed", "job", "status", "timesteps", "final eval", "best eval", "steps to solve"):
        table.add_column(header, no_wrap=header == "job")
    for row in final.seeds:
        table.add_row(str(row.seed), row.job_id, row.status, f"{row.timesteps:,}", _num(row.final_eval_return),
                      _num(row.best_eval_return), "" if row.steps_to_solve is None else f"{row.steps_to_solve:,}")
    console.print(table)
    summary = final.final_eval_return
    if summary is not None:
        console.print(f"final eval over {summary.n} seeds: IQM {summary.iqm:.2f} "
                      f"[95% CI {summary.iqm_ci_low:.2f}, {summary.iqm_ci_high:.2f}], mean {summary.mean:.2f} "
                      f"+- {summary.std:.2f}, median {summary.median:.2f}")
    if final.solved_threshold is not None:
        console.print(f"solved (eval >= {final.solved_threshold}): {final.fraction_solved:.0%} of seeds"
                      + (f", median {final.steps_to_solve.median:,.0f} steps" if final.steps_to_solve else ""))


def _num(value: float | None) -> str:
    return "" if value is None else f"{value:.2f}"


@group_.command(name="status")
@click.argument("group_id")
@click.option("--metric", "metrics", multiple=True, help="Metric to aggregate (default eval_return_mean).")
@click.option("--kind", type=click.Choice(["eval", "episode", "train"]), default="eval")
@click.option("--json", "as_json", is_flag=True, help="Print the GroupPublic with its curves as JSON.")
@click.pass_context
def group_status(ctx: click.Context, group_id: str, metrics: tuple[str, ...], kind: str, as_json: bool) -> None:
    """Show a group: its seeds, their final evaluations, and the aggregates over seeds."""
    try:
        group = _client(ctx).group(group_id, metrics=list(metrics) or None, kind=kind)
    except RLTrainError as exc:
        _fail(exc)
    if as_json:
        click.echo(group.model_dump_json())
        return
    _print_group(group)


@group_.command(name="list")
@click.option("--limit", type=int, default=20)
@click.pass_context
def group_list(ctx: click.Context, limit: int) -> None:
    """List groups, newest first: one tab-separated line each (id, state, agent, env, seeds, created)."""
    try:
        page = _client(ctx).list_groups(limit=limit)
    except RLTrainError as exc:
        _fail(exc)
    for group in page.data:
        click.echo("\t".join([group.id, group.state, group.job["agent"], group.job["env"], str(len(group.seeds)),
                              group.created_at.strftime("%Y-%m-%d %H:%M:%S")]))


@group_.command(name="export")
@click.argument("group_id")
@click.option("--format", "fmt", type=click.Choice(["csv", "tensorboard"]), default="csv", show_default=True,
              help="csv: the aggregate curves; tensorboard: each seed's metrics as a run.")
@click.option("--metric", "metrics", multiple=True, help="Metric of the curves (default eval_return_mean).")
@click.option("--kind", type=click.Choice(["eval", "episode", "train"]), default="eval")
@click.option("-o", "--output", default=None)
@click.pass_context
def group_export(ctx: click.Context, group_id: str, fmt: str, metrics: tuple[str, ...], kind: str,
                 output: str | None) -> None:
    """Export a group: its aggregate curves as CSV, or TensorBoard event files (one run per seed)."""
    client = _client(ctx)
    try:
        if fmt == "tensorboard":
            path = output or f"{group_id}-tensorboard.tar.gz"
            payload = client.export_tensorboard(group_id, path)
        else:
            path = output or f"{group_id}-curves.csv"
            payload = client.export_group_curves(group_id, path, metrics=list(metrics) or None, kind=kind)
    except RLTrainError as exc:
        _fail(exc)
    console.print(f"wrote {path} ({len(payload):,} bytes)")


def _group_action(what: str) -> click.Command:
    @click.argument("group_id")
    @click.pass_context
    def act(ctx: click.Context, group_id: str) -> None:
        client = _client(ctx)
        try:
            group = {"cancel": client.cancel_group, "pause": client.pause_group,
                     "resume": client.resume_group}[what](group_id)
        except RLTrainError as exc:
            _fail(exc)
        counts = ", ".join(f"{n} {status}" for status, n in group.status.items() if n)
        console.print(f"{group.id}: {group.state} ({counts})")

    act.__doc__ = {"cancel": "Cancel every unfinished job of a group.",
                   "pause": "Pause every queued or running job of a group.",
                   "resume": "Queue every paused job of a group again."}[what]
    return click.command(name=what)(act)


for _what in ("cancel", "pause", "resume"):
    group_.add_command(_group_action(_what))


@main.group(name="sweep")
def sweep_() -> None:
    """Sweeps: a hyperparameter search whose trials are groups of seeds."""


@sweep_.command(name="submit")
@_job_options
@click.option("--space", required=True, metavar="JSON",
              help='The search space: {"learning_rate": {"type": "float", "low": 1e-5, "high": 1e-2, "log": true}, '
                   '"n_steps": {"type": "choice", "choices": [64, 128]}}; @FILE reads it from a file.')
@click.option("--method", type=click.Choice(["tpe", "random", "grid"]), default="tpe", show_default=True)
@click.option("--trials", "n_trials", type=click.IntRange(1), required=True, help="Trials to run.")
@click.option("--seeds", default=None, help="Comma-separated seeds of every trial.")
@click.option("--n-seeds", type=click.IntRange(1), default=None, help="Instead of --seeds: seeds 0 to N-1.")
@click.option("--max-concurrent", type=click.IntRange(1), default=2, show_default=True)
@click.option("--pack", type=click.IntRange(1), default=1, show_default=True,
              help="Train up to this many of a trial's seeds together in one worker process (PPO).")
@click.option("--objective", "objective_metric", default="eval_return_mean", show_default=True)
@click.option("--mode", type=click.Choice(["max", "min"]), default="max", show_default=True)
@click.option("--aggregate", type=click.Choice(["iqm", "mean", "median"]), default="iqm", show_default=True)
@click.option("--at", "at_", type=click.Choice(["last", "best"]), default="last", show_default=True,
              help="Each seed's last or best evaluation.")
@click.option("--prune", type=click.Choice(["none", "median"]), default="none", show_default=True)
@click.option("--prune-startup", type=click.IntRange(0), default=5, show_default=True,
              help="Finished trials before pruning starts.")
@click.option("--prune-warmup", type=click.IntRange(0), default=1, show_default=True,
              help="Evaluations of a trial before it may be pruned.")
@click.option("--wait", "wait_", is_flag=True, help="Wait until the sweep has finished, then show it.")
@click.pass_context
def sweep_submit(ctx: click.Context, space: str, method: str, n_trials: int, seeds: str | None, n_seeds: int | None,
                 max_concurrent: int, pack: int, objective_metric: str, mode: str, aggregate: str, at_: str,
                 prune: str, prune_startup: int, prune_warmup: int, wait_: bool, **options: Any) -> None:
    """Submit a sweep: rltrain sweep submit ppo CartPole-v1 --timesteps 50000 --eval-every 5000 --n-seeds 3
    --trials 24 --space '{"learning_rate": {"type": "float", "low": 1e-5, "high": 1e-2, "log": true}}'
    --prune median --wait"""
    seed_list, count = _seed_list(seeds, n_seeds)
    try:
        text = Path(space[1:]).read_text() if space.startswith("@") else space
        parsed = json.loads(text)
    except (OSError, ValueError) as exc:
        raise click.BadParameter(f"not JSON: {exc}", param_hint="--space") from None
    client = _client(ctx)
    try:
        sweep = client.submit_sweep(
            job=_job_fields(**options), space=parsed, n_trials=n_trials, method=method, seeds=seed_list,
            n_seeds=count, max_concurrent=max_concurrent, pack=pack,
            objective={"metric": objective_metric, "mode": mode, "aggregate": aggregate, "at": at_},
            pruner={"type": prune, "n_startup_trials": prune_startup, "n_warmup_evaluations": prune_warmup})
        console.print(f"submitted sweep [bold]{sweep.id}[/bold]: {n_trials} trials, {method}")
        if wait_:
            sweep = client.wait_sweep(sweep.id, timeout=30 * 86400)
            _print_sweep(sweep)
    except RLTrainError as exc:
        _fail(exc, {**SUBMIT_FLAGS, "n_trials": "--trials", "max_concurrent": "--max-concurrent",
                    "objective.metric": "--objective", "seeds": "--seeds", "n_seeds": "--n-seeds", "pack": "--pack"})


def _print_sweep(sweep: Sweep) -> None:
    counts = ", ".join(f"{n} {state}" for state, n in sweep.trial_counts.items() if n)
    console.print(f"[bold]{sweep.id}[/bold] {sweep.status}: {counts or 'no trials yet'}")
    table = Table()
    for header in ("trial", "state", "objective", "hyperparameters", "group"):
        table.add_column(header, no_wrap=header == "group")
    for trial in sweep.trials:
        table.add_row(str(trial.number), trial.state, _num(trial.objective if trial.objective is not None
                                                           else trial.last_intermediate),
                      json.dumps(trial.hyperparameters), trial.group_id or (trial.error or "")[:60])
    console.print(table)
    if sweep.best is not None:
        console.print(f"best: trial {sweep.best.number}, objective {sweep.best.objective:.2f}, "
                      f"{json.dumps(sweep.best.hyperparameters)} (group {sweep.best.group_id})")


@sweep_.command(name="status")
@click.argument("sweep_id")
@click.option("--json", "as_json", is_flag=True, help="Print the SweepPublic as JSON.")
@click.pass_context
def sweep_status(ctx: click.Context, sweep_id: str, as_json: bool) -> None:
    """Show a sweep: its trials ranked by objective, and the best."""
    try:
        sweep = _client(ctx).sweep(sweep_id)
    except RLTrainError as exc:
        _fail(exc)
    if as_json:
        click.echo(sweep.model_dump_json())
        return
    _print_sweep(sweep)


@sweep_.command(name="list")
@click.option("--limit", type=int, default=20)
@click.pass_context
def sweep_list(ctx: click.Context, limit: int) -> None:
    """List sweeps, newest first: one tab-separated line each (id, status, trials, best objective)."""
    try:
        page = _client(ctx).list_sweeps(limit=limit)
    except RLTrainError as exc:
        _fail(exc)
    for sweep in page.data:
        best = "" if sweep.best is None else _num(sweep.best.objective)
        click.echo("\t".join([sweep.id, sweep.status, str(len(sweep.trials)), best]))


@sweep_.command(name="cancel")
@click.argument("sweep_id")
@click.pass_context
def sweep_cancel(ctx: click.Context, sweep_id: str) -> None:
    """Stop a sweep: no more trials; its running trials' jobs are cancelled."""
    try:
        sweep = _client(ctx).cancel_sweep(sweep_id)
    except RLTrainError as exc:
        _fail(exc)
    console.print(f"{sweep.id}: {sweep.status}")


if __name__ == "__main__":
    main()
