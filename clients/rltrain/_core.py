"""Every request of the SDK, once, without I/O: build it, retry it, parse the answer.

Each operation is a *flow*: a generator that yields what it needs done (``Exchange``: one HTTP
request; ``Sleep``: a pause) and gets back the result (an ``httpx.Response``, or the transport error
thrown into it), and finally returns the operation's typed value. ``Client`` drives flows with blocking
I/O and ``AsyncClient`` with coroutines, each in a dozen lines (``drive``), so a retry, a page loop, a
poll or a checksum is written once for both, in the sans-I/O style of httpx and h11.
"""

from __future__ import annotations

import hashlib
import json
import os
import uuid
from collections.abc import Callable, Generator
from dataclasses import dataclass, field
from typing import Any, TypeVar
from urllib.parse import urlencode, urlsplit, urlunsplit

import httpx

from rltrain._errors import NotFound, RLTrainError, Timeout, TransportError, Unauthorized, error_for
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
from rltrain.paths import key_sources, read_local_key

T = TypeVar("T")

DEFAULT_API_URL = "http://127.0.0.1:8000"
API_PREFIX = "/api/v1"
RETRY_STATUSES = frozenset({429, 502, 503, 504})
PAGE_SIZE = 5000  # items per request when a flow reads a whole listing

# WebSocket close codes of the events socket (docs/architecture.md).
WS_CLOSE_BAD_REQUEST = 4400
WS_CLOSE_UNAUTHORIZED = 4401
WS_CLOSE_NOT_FOUND = 4404


@dataclass(frozen=True)
class Exchange:
    """One HTTP request to send; the driver sends back the ``httpx.Response`` or throws the
    ``httpx.TransportError``."""

    method: str
    path: str
    params: dict[str, Any] | None = None
    json: Any = None
    headers: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class Sleep:
    seconds: float


Flow = Generator[Exchange | Sleep, Any, T]


@dataclass(frozen=True)
class Settings:
    """What every flow of one client shares."""

    base_url: str
    api_key: str | None
    max_retries: int = 5
    api_key_source: str | None = None  # where the key came from, for a 401's message


def client_settings(base_url: str | None, api_key: str | None, max_retries: int) -> Settings:
    """The server URL (argument, ``RLTRAIN_API_URL``, default) and the key (argument,
    ``RLTRAIN_API_KEY``, the local server's key file)."""
    url = (base_url or os.environ.get("RLTRAIN_API_URL") or DEFAULT_API_URL).rstrip("/")
    if api_key is not None:
        return Settings(url, api_key, max_retries, "the api_key argument")
    if os.environ.get("RLTRAIN_API_KEY"):
        return Settings(url, os.environ["RLTRAIN_API_KEY"], max_retries, "RLTRAIN_API_KEY")
    key, path = read_local_key()
    return Settings(url, key, max_retries, str(path) if key else None)


def default_headers(settings: Settings) -> dict[str, str]:
    headers = {"User-Agent": "rltrain-sdk/0.1"}
    if settings.api_key:
        headers["Authorization"] = f"Bearer {settings.api_key}"
    return headers


def backoff(attempt: int, retry_after: str | None) -> float:
    """Seconds before retry ``attempt``: the server's Retry-After when it gave one, else exponential."""
    if retry_after and retry_after.isdigit():
        return min(float(retry_after), 60.0)
    return min(0.2 * 2**attempt, 5.0)


def _send(settings: Settings, exchange: Exchange, retry: bool) -> Flow[httpx.Response]:
    """Send with retries on transient failures (connection errors, 429 after its Retry-After,
    502/503/504) when ``retry``; a final failure becomes a typed error."""
    attempts = settings.max_retries + 1 if retry else 1
    for attempt in range(attempts):
        last = attempt == attempts - 1
        try:
            response: httpx.Response = yield exchange
        except httpx.TransportError as exc:
            if last:
                raise TransportError(f"{exchange.method} {exchange.path}: {exc}") from exc
            yield Sleep(backoff(attempt, None))
            continue
        if response.is_success:
            return response
        if last or response.status_code not in RETRY_STATUSES:
            raise _error(settings, response)
        yield Sleep(backoff(attempt, response.headers.get("retry-after")))
    raise AssertionError("unreachable")


def _error(settings: Settings, response: httpx.Response) -> RLTrainError:
    try:
        body: Any = response.json()
    except ValueError:
        body = response.text
    error = error_for(response.status_code, body)
    if isinstance(error, Unauthorized):
        error.message += f" ({describe_key_source(settings)})"
        error.args = (f"{error.status_code} {error.code}: {error.message}",)
    return error


def describe_key_source(settings: Settings) -> str:
    """Where the SDK looked for a key and what it sent: the hint a 401 carries."""
    if settings.api_key_source:
        return f"sent the key from {settings.api_key_source}"
    return "no API key was found; looked in " + ", ".join(key_sources())


def _json(settings: Settings, method: str, path: str, parse: Callable[[Any], T], *, retry: bool | None = None,
          **kwargs: Any) -> Flow[T]:
    url = path if path.startswith("/healthz") else f"{API_PREFIX}{path}"
    response = yield from _send(settings, Exchange(method, url, **kwargs), method == "GET" if retry is None else retry)
    return parse(response.json())


def health(s: Settings) -> Flow[Health]:
    """The server's health, asked once: a 503 (the database unreachable or unwritable) is an answer too."""
    try:
        response: httpx.Response = yield Exchange("GET", "/healthz")
    except httpx.TransportError as exc:
        raise TransportError(f"GET /healthz: {exc}") from exc
    if response.status_code not in (200, 503):
        raise _error(s, response)
    return Health.model_validate(response.json())


def submit(s: Settings, fields: dict[str, Any], idempotency_key: str | None) -> Flow[Job]:
    unknown = set(fields) - set(JobFields.__annotations__)
    if unknown:
        raise TypeError(f"submit() got unexpected fields: {', '.join(sorted(unknown))}")
    body = {k: v for k, v in fields.items() if v is not None}
    # The Idempotency-Key (generated unless given) makes the retries after a transient failure safe.
    headers = {"Idempotency-Key": idempotency_key or uuid.uuid4().hex}
    return (yield from _json(s, "POST", "/jobs", Job.model_validate, json=body, headers=headers, retry=True))


def submit_group(s: Settings, fields: dict[str, Any], seeds: list[int] | None, n_seeds: int | None,
                 idempotency_key: str | None, pack: int = 1) -> Flow[Group]:
    """``POST /groups``: the job fields (as ``submit()`` takes them, without ``seed``) once per seed."""
    unknown = set(fields) - set(JobFields.__annotations__)
    if unknown:
        raise TypeError(f"submit_group() got unexpected fields: {', '.join(sorted(unknown))}")
    body: dict[str, Any] = {"job": {k: v for k, v in fields.items() if v is not None}}
    if seeds is not None:
        body["seeds"] = list(seeds)
    if n_seeds is not None:
        body["n_seeds"] = n_seeds
    if pack != 1:
        body["pack"] = pack
    headers = {"Idempotency-Key": idempotency_key or uuid.uuid4().hex}
    return (yield from _json(s, "POST", "/groups", Group.model_validate, json=body, headers=headers, retry=True))


def get_group(s: Settings, group_id: str, metrics: list[str] | None, kind: str, points: int,
              min_seed_fraction: float) -> Flow[Group]:
    params: dict[str, Any] = {"kind": kind, "points": points, "min_seed_fraction": min_seed_fraction}
    if metrics:
        params["metric"] = list(metrics)
    return (yield from _json(s, "GET", f"/groups/{group_id}", Group.model_validate, params=params))


def list_groups(s: Settings, limit: int, cursor: str | None) -> Flow[GroupPage]:
    params = {k: v for k, v in {"limit": limit, "cursor": cursor}.items() if v is not None}
    return (yield from _json(s, "GET", "/groups", GroupPage.model_validate, params=params))


def group_action(s: Settings, group_id: str, name: str) -> Flow[Group]:
    """``cancel``, ``pause`` or ``resume`` every job of the group it applies to."""
    return (yield from _json(s, "POST", f"/groups/{group_id}/{name}", Group.model_validate))


def wait_group(s: Settings, group_id: str, timeout: float, poll_interval: float,
               clock: Callable[[], float]) -> Flow[Group]:
    """Poll until every job of the group has finished; then the group with its statistics."""
    yield from poll(lambda: get_group(s, group_id, None, "eval", 2, 0.5), lambda group: group.is_finished,
                    lambda group: f"group {group_id} still {group.state} ({group.status})", timeout, poll_interval,
                    clock)
    return (yield from get_group(s, group_id, None, "eval", 100, 0.5))


def clone(s: Settings, job_id: str, overrides: dict[str, Any], idempotency_key: str | None) -> Flow[Job]:
    headers = {"Idempotency-Key": idempotency_key or uuid.uuid4().hex}
    return (yield from _json(s, "POST", f"/jobs/{job_id}/clone", Job.model_validate, json=overrides, headers=headers,
                             retry=True))


def export(s: Settings, path: str, params: dict[str, Any] | None = None) -> Flow[bytes]:
    """The bytes of an export (``/jobs/{id}/metrics.csv``, ``/groups/{id}/tensorboard``, ...)."""
    response = yield from _send(s, Exchange("GET", f"{API_PREFIX}{path}", params=params), retry=True)
    return response.content


def submit_sweep(s: Settings, body: dict[str, Any], idempotency_key: str | None) -> Flow[Sweep]:
    headers = {"Idempotency-Key": idempotency_key or uuid.uuid4().hex}
    return (yield from _json(s, "POST", "/sweeps", Sweep.model_validate, json=body, headers=headers, retry=True))


def get_sweep(s: Settings, sweep_id: str) -> Flow[Sweep]:
    return (yield from _json(s, "GET", f"/sweeps/{sweep_id}", Sweep.model_validate))


def list_sweeps(s: Settings, limit: int, cursor: str | None) -> Flow[SweepPage]:
    params = {k: v for k, v in {"limit": limit, "cursor": cursor}.items() if v is not None}
    return (yield from _json(s, "GET", "/sweeps", SweepPage.model_validate, params=params))


def cancel_sweep(s: Settings, sweep_id: str) -> Flow[Sweep]:
    return (yield from _json(s, "POST", f"/sweeps/{sweep_id}/cancel", Sweep.model_validate))


def wait_sweep(s: Settings, sweep_id: str, timeout: float, poll_interval: float,
               clock: Callable[[], float]) -> Flow[Sweep]:
    return (yield from poll(lambda: get_sweep(s, sweep_id), lambda sweep: sweep.is_finished,
                            lambda sweep: f"sweep {sweep_id} still running ({sweep.trial_counts})", timeout,
                            poll_interval, clock))


def get(s: Settings, job_id: str) -> Flow[Job]:
    return (yield from _json(s, "GET", f"/jobs/{job_id}", Job.model_validate))


def list_jobs(s: Settings, status: str | None, agent: str | None, env: str | None, limit: int,
              cursor: str | None) -> Flow[JobPage]:
    params = {k: v for k, v in {"status": status, "agent": agent, "env": env, "limit": limit,
                                 "cursor": cursor}.items() if v is not None}
    return (yield from _json(s, "GET", "/jobs", JobPage.model_validate, params=params))


def action(s: Settings, job_id: str, name: str) -> Flow[Job]:
    """``cancel``, ``pause`` or ``resume``."""
    return (yield from _json(s, "POST", f"/jobs/{job_id}/{name}", Job.model_validate))


def poll(fetch: Callable[[], Flow[T]], finished: Callable[[T], bool], still: Callable[[T], str], timeout: float,
         poll_interval: float, clock: Callable[[], float]) -> Flow[T]:
    """``fetch`` every ``poll_interval`` until ``finished``; after ``timeout``, ``Timeout`` saying how it
    ``still`` is."""
    deadline = clock() + timeout
    while True:
        value = yield from fetch()
        if finished(value):
            return value
        if clock() >= deadline:
            raise Timeout(f"{still(value)} after {timeout} s")
        yield Sleep(min(poll_interval, max(deadline - clock(), 0.01)))


def wait(s: Settings, job_id: str, timeout: float, poll_interval: float, clock: Callable[[], float]) -> Flow[Job]:
    return (yield from poll(lambda: get(s, job_id), lambda job: job.is_finished,
                            lambda job: f"job {job_id} still {job.status}", timeout, poll_interval, clock))


def _all_pages(s: Settings, path: str, params: dict[str, Any], parse: Callable[[Any], T]) -> Flow[list[T]]:
    """Every item of a paged listing (``{"data": [...], "next_after": seq or null}``) after ``params["after"]``."""
    out: list[T] = []
    while True:
        page = yield from _json(s, "GET", path, dict, params={**params, "limit": PAGE_SIZE})
        out.extend(parse(item) for item in page["data"])
        if page["next_after"] is None:
            return out
        params = {**params, "after": page["next_after"]}


def _history_params(after: int, include_superseded: bool, **extra: Any) -> dict[str, Any]:
    params: dict[str, Any] = {"after": after, **{k: v for k, v in extra.items() if v}}
    if include_superseded:
        params["include_superseded"] = "true"
    return params


def metrics(s: Settings, job_id: str, kind: str | None, after: int, include_superseded: bool) -> Flow[list[Metric]]:
    return (yield from _all_pages(s, f"/jobs/{job_id}/metrics", _history_params(after, include_superseded, kind=kind),
                                  Metric.model_validate))


def stored_events(s: Settings, job_id: str, after: int, include_superseded: bool) -> Flow[list[Event]]:
    """Every event stored so far after ``after`` (all pages)."""
    return (yield from _all_pages(s, f"/jobs/{job_id}/events", _history_params(after, include_superseded),
                                  Event.model_validate))


def checkpoints(s: Settings, job_id: str) -> Flow[list[Checkpoint]]:
    return (yield from _json(s, "GET", f"/jobs/{job_id}/checkpoints",
                             lambda body: [Checkpoint.model_validate(c) for c in body["data"]]))


def download_checkpoint(s: Settings, job_id: str, checkpoint: str) -> Flow[bytes]:
    """The checkpoint's bytes, checked against the sha256 the server recorded for it."""
    url = f"{API_PREFIX}/jobs/{job_id}/checkpoints/{checkpoint}/download"
    response = yield from _send(s, Exchange("GET", url), retry=True)
    expected = response.headers.get("x-checkpoint-sha256")
    if expected and hashlib.sha256(response.content).hexdigest() != expected:
        raise TransportError("downloaded checkpoint does not match its sha256; the transfer was corrupted")
    return response.content


def predict(s: Settings, job_id: str, observations: list[Any], checkpoint: str) -> Flow[list[Any]]:
    body = {"observations": observations, "checkpoint": checkpoint}
    return (yield from _json(s, "POST", f"/jobs/{job_id}/predict", lambda b: list(b["actions"]), json=body))


def policy_table(s: Settings, job_id: str, checkpoint: str) -> Flow[PolicyTable]:
    return (yield from _json(s, "GET", f"/jobs/{job_id}/policy", PolicyTable.model_validate,
                             params={"checkpoint": checkpoint}))


def agents(s: Settings) -> Flow[list[AgentInfo]]:
    return (yield from _json(s, "GET", "/agents", lambda body: [AgentInfo.model_validate(a) for a in body]))


def envs(s: Settings) -> Flow[list[EnvInfo]]:
    return (yield from _json(s, "GET", "/envs", lambda body: [EnvInfo.model_validate(e) for e in body]))


# --- the events socket: what both clients decide the same way ---------------------------------------

def events_url(s: Settings, job_id: str, after: int, include_superseded: bool = False) -> str:
    parts = urlsplit(s.base_url)
    scheme = "wss" if parts.scheme == "https" else "ws"
    query: dict[str, Any] = {"after": after}
    if include_superseded:
        query["include_superseded"] = "true"
    return urlunsplit((scheme, parts.netloc, f"{parts.path}{API_PREFIX}/jobs/{job_id}/events", urlencode(query), ""))


def error_for_close(s: Settings, job_id: str, code: int | None, reason: str) -> RLTrainError | None:
    """The error a refusing close code stands for, or None for a normal end."""
    if code == WS_CLOSE_NOT_FOUND:
        return NotFound(404, "not_found", reason or f"job '{job_id}' not found")
    if code == WS_CLOSE_UNAUTHORIZED:
        return Unauthorized(401, "unauthorized", f"{reason or 'a valid API key is required'} "
                                                 f"({describe_key_source(s)})")
    if code == WS_CLOSE_BAD_REQUEST:
        return error_for(400, {"error": {"code": "bad_request", "message": reason}})
    return None


def handshake_error(status_code: int, body: bytes | bytearray | None) -> RLTrainError:
    try:
        parsed: Any = json.loads(body or b"")
    except ValueError:
        parsed = (body or b"").decode(errors="replace")
    return error_for(status_code, parsed)


#: Seconds a closing event socket waits for the server's close frame. Leaving a stream early (a ``break``,
#: an exception) closes it while the server may still be sending a backlog the client no longer reads;
#: past this the connection is dropped instead of waiting out the handshake.
CLOSE_TIMEOUT = 0.5


def reconnect_delay(failures: int) -> float:
    return min(0.2 * 2**failures, 5.0)
