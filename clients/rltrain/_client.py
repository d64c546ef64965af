"""The synchronous client: drives the shared request flows (``_core.py``) with blocking I/O."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, TypeVar

import httpx
from typing_extensions import Unpack

from rltrain import _core
from rltrain._errors import TransportError
from rltrain._models import (
    AgentInfo,
    Checkpoint,
    EnvInfo,
    Event,
    Group,
    GroupPage,
    Health,
    Job,
    JobFields,
    JobPage,
    Metric,
    PolicyTable,
    Sweep,
    SweepPage,
)
from rltrain.policy import Policy

T = TypeVar("T")


class Client:
    """Talks to an rltrain server over HTTP and WebSocket.

    ``base_url`` defaults to ``RLTRAIN_API_URL``, then ``http://127.0.0.1:8000``; ``api_key`` to
    ``RLTRAIN_API_KEY``, then the key the local ``rltrain serve`` saved (``rltrain.paths.key_file()``).
    ``http_client`` replaces the internal ``httpx.Client`` (for example Starlette's ``TestClient``, to run
    against an app in-process). GETs and submissions are retried on transient failures.
    """

    def __init__(self, base_url: str | None = None, *, api_key: str | None = None, timeout: float = 30.0,
                 http_client: httpx.Client | None = None, transport: httpx.BaseTransport | None = None,
                 max_retries: int = 5):
        self.settings = _core.client_settings(base_url, api_key, max_retries)
        self._http = http_client or httpx.Client(base_url=self.settings.base_url, timeout=timeout,
                                                 transport=transport)
        self._http.headers.update(_core.default_headers(self.settings))

    @property
    def base_url(self) -> str:
        return self.settings.base_url

    def close(self) -> None:
        """Close the HTTP connections."""
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _drive(self, flow: _core.Flow[T]) -> T:
        """Run a flow: send its exchanges, sleep its sleeps, return its value."""
        reply: Any = None
        error: BaseException | None = None
        while True:
            try:
                step = flow.throw(error) if error is not None else flow.send(reply)
            except StopIteration as stop:
                return stop.value
            reply, error = None, None
            if isinstance(step, _core.Sleep):
                time.sleep(step.seconds)
                continue
            try:
                reply = self._http.request(step.method, step.path, params=step.params, json=step.json,
                                           headers=step.headers)
            except httpx.TransportError as exc:
                error = exc

    def health(self) -> Health:
        """The server's ``/healthz``."""
        return self._drive(_core.health(self.settings))

    def submit(self, *, idempotency_key: str | None = None, **fields: Unpack[JobFields]) -> Job:
        """Submit a job; takes every field of JobCreate as a keyword argument and returns the created job.

        The request carries an Idempotency-Key (generated unless given), so the retries after a
        transient failure never create a second job.
        """
        return self._drive(_core.submit(self.settings, dict(fields), idempotency_key))

    def submit_group(self, *, seeds: list[int] | None = None, n_seeds: int | None = None, pack: int = 1,
                     idempotency_key: str | None = None, **fields: Unpack[JobFields]) -> Group:
        """Submit one job spec once per seed (``seeds``, or ``n_seeds`` for seeds 0 to n-1); takes the
        fields of ``submit()`` except ``seed``. All the jobs are created or none. ``pack``: train up to
        that many seeds together in one worker process as one batched model (PPO)."""
        return self._drive(_core.submit_group(self.settings, dict(fields), seeds, n_seeds, idempotency_key, pack))

    def group(self, group_id: str, *, metrics: list[str] | None = None, kind: str = "eval", points: int = 100,
              min_seed_fraction: float = 0.5) -> Group:
        """A group with its statistics over seeds: per metric (default ``eval_return_mean``) the curve of
        mean, std, median, IQM and its 95 % CI on a common grid, and the final-performance table."""
        return self._drive(_core.get_group(self.settings, group_id, metrics, kind, points, min_seed_fraction))

    def list_groups(self, *, limit: int = 50, cursor: str | None = None) -> GroupPage:
        """One page of groups, newest first."""
        return self._drive(_core.list_groups(self.settings, limit, cursor))

    def cancel_group(self, group_id: str) -> Group:
        """Cancel every unfinished job of the group."""
        return self._drive(_core.group_action(self.settings, group_id, "cancel"))

    def pause_group(self, group_id: str) -> Group:
        """Pause every queued or running job of the group."""
        return self._drive(_core.group_action(self.settings, group_id, "pause"))

    def resume_group(self, group_id: str) -> Group:
        """Queue every paused job of the group again."""
        return self._drive(_core.group_action(self.settings, group_id, "resume"))

    def wait_group(self, group_id: str, timeout: float = 600.0, poll_interval: float = 1.0) -> Group:
        """Poll until every job of the group has finished; returns the group with its statistics."""
        return self._drive(_core.wait_group(self.settings, group_id, timeout, poll_interval, time.monotonic))

    def clone(self, job_id: str, *, idempotency_key: str | None = None, **overrides: Any) -> Job:
        """A new job from this one's resolved spec with ``overrides`` (any submit() field but agent and env;
        hyperparameters, env_kwargs, eval and checkpoint merge key by key). Without ``seed`` the clone keeps
        the original's and trains the same way."""
        return self._drive(_core.clone(self.settings, job_id, overrides, idempotency_key))

    def export_metrics(self, job_id: str, path: str | Path | None = None, *, format: str = "csv",
                       kind: str | None = None) -> bytes:
        """Every metric of the job (or of one ``kind``) as ``csv`` or ``jsonl``; also written to ``path``."""
        if format not in ("csv", "jsonl"):
            raise ValueError(f"format is csv or jsonl, not {format!r}")
        params = {"kind": kind} if kind else None
        payload = self._drive(_core.export(self.settings, f"/jobs/{job_id}/metrics.{format}", params))
        return _written(payload, path)

    def export_group_curves(self, group_id: str, path: str | Path | None = None, *,
                            metrics: list[str] | None = None, kind: str = "eval", points: int = 100) -> bytes:
        """The group's aggregate curves as CSV (one row per metric and grid point); also written to ``path``."""
        params: dict[str, Any] = {"kind": kind, "points": points, **({"metric": list(metrics)} if metrics else {})}
        payload = self._drive(_core.export(self.settings, f"/groups/{group_id}/curves.csv", params))
        return _written(payload, path)

    def export_onnx(self, job_id: str, checkpoint: str = "best", path: str | Path | None = None) -> bytes:
        """The checkpoint's greedy policy as an ONNX model (input ``observation``; outputs ``action`` and
        ``values``; spaces and versions in its metadata); also written to ``path``. Tabular policies:
        ``policy_table()``."""
        payload = self._drive(_core.export(self.settings, f"/jobs/{job_id}/checkpoints/{checkpoint}/onnx"))
        return _written(payload, path)

    def export_tensorboard(self, job_or_group_id: str, path: str | Path | None = None) -> bytes:
        """TensorBoard event files of a job (``job_...``) or of a group (``grp_...``, one run per seed), as a
        ``.tar.gz``; also written to ``path``."""
        kind = "groups" if job_or_group_id.startswith("grp_") else "jobs"
        payload = self._drive(_core.export(self.settings, f"/{kind}/{job_or_group_id}/tensorboard"))
        return _written(payload, path)

    def submit_sweep(self, *, job: dict[str, Any], space: dict[str, Any], n_trials: int, method: str = "tpe",
                     seeds: list[int] | None = None, n_seeds: int | None = None, max_concurrent: int = 2,
                     objective: dict[str, Any] | None = None, pruner: dict[str, Any] | None = None,
                     sampler_seed: int = 0, name: str | None = None, idempotency_key: str | None = None,
                     pack: int = 1) -> Sweep:
        """Start a hyperparameter search over ``space`` (name -> ``{"type": "float" | "int", "low", "high",
        "log"}`` or ``{"type": "choice", "choices": [...]}``); each trial trains ``job`` (submit() fields
        without seed) with its hyperparameters on ``seeds`` (or seeds 0 to ``n_seeds`` - 1); ``pack``: up
        to that many of a trial's seeds train together in one worker process (PPO)."""
        body: dict[str, Any] = {"job": job, "space": space, "n_trials": n_trials, "method": method,
                                "max_concurrent": max_concurrent, "sampler_seed": sampler_seed}
        if pack != 1:
            body["pack"] = pack
        extra = {"seeds": seeds, "n_seeds": n_seeds, "objective": objective, "pruner": pruner, "name": name}
        body.update({k: v for k, v in extra.items() if v is not None})
        return self._drive(_core.submit_sweep(self.settings, body, idempotency_key))

    def sweep(self, sweep_id: str) -> Sweep:
        """A sweep: its trials ranked by objective, and the best so far."""
        return self._drive(_core.get_sweep(self.settings, sweep_id))

    def list_sweeps(self, *, limit: int = 50, cursor: str | None = None) -> SweepPage:
        """One page of sweeps, newest first."""
        return self._drive(_core.list_sweeps(self.settings, limit, cursor))

    def cancel_sweep(self, sweep_id: str) -> Sweep:
        """Stop a sweep: no more trials, and its running trials' jobs cancelled."""
        return self._drive(_core.cancel_sweep(self.settings, sweep_id))

    def wait_sweep(self, sweep_id: str, timeout: float = 3600.0, poll_interval: float = 2.0) -> Sweep:
        """Poll until the sweep has finished (or was cancelled)."""
        return self._drive(_core.wait_sweep(self.settings, sweep_id, timeout, poll_interval, time.monotonic))

    def get(self, job_id: str) -> Job:
        """One job."""
        return self._drive(_core.get(self.settings, job_id))

    def list_jobs(self, *, status: str | None = None, agent: str | None = None, env: str | None = None,
                  limit: int = 50, cursor: str | None = None) -> JobPage:
        """One page of jobs, newest first; pass ``next_cursor`` back as ``cursor`` for the next."""
        return self._drive(_core.list_jobs(self.settings, status, agent, env, limit, cursor))

    def cancel(self, job_id: str) -> Job:
        """Cancel a job: a queued or paused one at once, a running one within about a second."""
        return self._drive(_core.action(self.settings, job_id, "cancel"))

    def pause(self, job_id: str) -> Job:
        """Pause a job (it checkpoints and stops); ``resume()`` continues it from there."""
        return self._drive(_core.action(self.settings, job_id, "pause"))

    def resume(self, job_id: str) -> Job:
        """Queue a paused job again; it continues from its checkpoint."""
        return self._drive(_core.action(self.settings, job_id, "resume"))

    def wait(self, job_id: str, timeout: float = 600.0, poll_interval: float = 1.0) -> Job:
        """Poll until the job finishes; raise ``Timeout`` after ``timeout`` seconds."""
        return self._drive(_core.wait(self.settings, job_id, timeout, poll_interval, time.monotonic))

    def metrics(self, job_id: str, *, kind: str | None = None, after: int = 0,
                include_superseded: bool = False) -> list[Metric]:
        """Every metric after ``after`` (all pages). Metrics a lost attempt wrote past the checkpoint the
        job resumed from are left out unless ``include_superseded``."""
        return self._drive(_core.metrics(self.settings, job_id, kind, after, include_superseded))

    def stored_events(self, job_id: str, *, after: int = 0, include_superseded: bool = False) -> list[Event]:
        """Every event stored so far after ``after``, without waiting for more (``events()`` follows live)."""
        return self._drive(_core.stored_events(self.settings, job_id, after, include_superseded))

    def checkpoints(self, job_id: str) -> list[Checkpoint]:
        """The job's stored checkpoints."""
        return self._drive(_core.checkpoints(self.settings, job_id))

    def download_checkpoint(self, job_id: str, checkpoint: str = "best", path: str | Path | None = None) -> bytes:
        """The checkpoint's bytes (``best``, ``latest`` or an id), checked against their sha256, also
        written to ``path`` if given."""
        payload = self._drive(_core.download_checkpoint(self.settings, job_id, checkpoint))
        if path is not None:
            Path(path).write_bytes(payload)
        return payload

    def load_policy(self, job_id: str, checkpoint: str = "best") -> Policy:
        """The trained policy, to act with locally (needs ``rltrain[policy]``: numpy and safetensors;
        without them it raises ``MissingExtra``)."""
        return Policy.from_bytes(self.download_checkpoint(job_id, checkpoint))

    def predict(self, job_id: str, observations: list[Any], checkpoint: str = "best") -> list[Any]:
        """Greedy actions the server's copy of a checkpoint takes for a batch of observations."""
        return self._drive(_core.predict(self.settings, job_id, observations, checkpoint))

    def policy_table(self, job_id: str, checkpoint: str = "best") -> PolicyTable:
        """A tabular agent's Q-table and greedy actions (GridWorld: also a grid of moves)."""
        return self._drive(_core.policy_table(self.settings, job_id, checkpoint))

    def agents(self) -> list[AgentInfo]:
        """The agent catalogue: spaces, hyperparameter schema and defaults of each agent."""
        return self._drive(_core.agents(self.settings))

    def envs(self) -> list[EnvInfo]:
        """The environment catalogue: spaces and the kwargs schema of each allowed environment."""
        return self._drive(_core.envs(self.settings))

    def events(self, job_id: str, after: int = 0, *, reconnect: bool = True, max_reconnects: int = 20,
               include_superseded: bool = False) -> Iterator[Event]:
        """The job's events from ``after`` on, live; ends after the terminal status event (at once for a
        finished job whose events end at or before ``after``).

        A dropped connection is reopened from the last ``seq`` seen, so nothing is missed or repeated.
        """
        from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus
        from websockets.sync.client import connect

        headers = _core.default_headers(self.settings)
        failures = 0
        while True:
            url = _core.events_url(self.settings, job_id, after, include_superseded)
            try:
                with connect(url, additional_headers=headers, open_timeout=10, close_timeout=_core.CLOSE_TIMEOUT) as ws:
                    failures = 0
                    for message in ws:
                        event = Event.model_validate_json(message)
                        after = event.seq
                        yield event
                        if event.is_terminal:
                            return
                    return  # closed normally: the job had nothing more to send
            except InvalidStatus as exc:
                raise _core.handshake_error(exc.response.status_code, exc.response.body) from None
            except (ConnectionClosed, InvalidHandshake, OSError) as exc:
                if isinstance(exc, ConnectionClosed) and exc.rcvd is not None:
                    refusal = _core.error_for_close(self.settings, job_id, exc.rcvd.code, exc.rcvd.reason)
                    if refusal is not None:
                        raise refusal from None
                    if exc.rcvd.code == 1000:
                        return
                failures += 1
                if not reconnect or failures > max_reconnects:
                    raise TransportError(f"event stream of {job_id}: {exc}") from exc
                time.sleep(_core.reconnect_delay(failures))


def _written(payload: bytes, path: str | Path | None) -> bytes:
    if path is not None:
        Path(path).write_bytes(payload)
    return payload
