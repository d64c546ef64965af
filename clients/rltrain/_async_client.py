"""The asynchronous client: the same methods as ``Client``, as coroutines; ``events()`` is an async iterator."""

from __future__ import annotations

import asyncio
import time
import uuid
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import httpx

from rltrain._base import API_PREFIX, RETRY_STATUSES, BaseClient, metric_params
from rltrain._errors import Timeout, TransportError
from rltrain._models import Checkpoint, Event, Job, JobPage, Metric


class AsyncClient(BaseClient):
    """Async twin of ``Client``. ``transport=httpx.ASGITransport(app)`` runs against an app in-process."""

    def __init__(self, base_url: str | None = None, *, api_key: str | None = None, timeout: float = 30.0,
                 http_client: httpx.AsyncClient | None = None, transport: httpx.AsyncBaseTransport | None = None,
                 max_retries: int = 5):
        super().__init__(base_url, api_key, max_retries)
        self._http = http_client or httpx.AsyncClient(base_url=self.base_url, timeout=timeout, transport=transport)
        self._http.headers.update(self.headers)

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def _request(self, method: str, path: str, *, retry: bool | None = None, raw: bool = False,
                       **kwargs: Any) -> Any:
        """One API call. GETs and submissions (which carry an Idempotency-Key) are retried on transient
        failures: connection errors, 429 (after its Retry-After) and 502/503/504."""
        url = path if path.startswith("/healthz") else f"{API_PREFIX}{path}"
        retry = method == "GET" if retry is None else retry
        for attempt in range(self.max_retries + 1 if retry else 1):
            last = attempt >= self.max_retries or not retry
            try:
                response = await self._http.request(method, url, **kwargs)
            except httpx.TransportError as exc:
                if last:
                    raise TransportError(f"{method} {url}: {exc}") from exc
                await asyncio.sleep(self.backoff(attempt, None))
                continue
            if last or response.status_code not in RETRY_STATUSES:
                return response if raw and response.is_success else self.parse(response)
            await asyncio.sleep(self.backoff(attempt, response.headers.get("retry-after")))
        raise AssertionError("unreachable")

    async def health(self) -> dict[str, Any]:
        return await self._request("GET", "/healthz")

    async def submit(self, *, idempotency_key: str | None = None, **fields: Any) -> Job:
        """Submit a job; retried safely under one Idempotency-Key (generated unless given)."""
        headers = {"Idempotency-Key": idempotency_key or uuid.uuid4().hex}
        body = self.submit_body(fields)
        return Job.model_validate(await self._request("POST", "/jobs", json=body, headers=headers, retry=True))

    async def get(self, job_id: str) -> Job:
        return Job.model_validate(await self._request("GET", f"/jobs/{job_id}"))

    async def list(self, *, status: str | None = None, agent: str | None = None, env: str | None = None,
                   limit: int = 50, cursor: str | None = None) -> JobPage:
        params = {k: v for k, v in {"status": status, "agent": agent, "env": env, "limit": limit,
                                     "cursor": cursor}.items() if v is not None}
        return JobPage.model_validate(await self._request("GET", "/jobs", params=params))

    async def cancel(self, job_id: str) -> Job:
        return Job.model_validate(await self._request("POST", f"/jobs/{job_id}/cancel"))

    async def pause(self, job_id: str) -> Job:
        return Job.model_validate(await self._request("POST", f"/jobs/{job_id}/pause"))

    async def resume(self, job_id: str) -> Job:
        return Job.model_validate(await self._request("POST", f"/jobs/{job_id}/resume"))

    async def wait(self, job_id: str, timeout: float = 600.0, poll_interval: float = 1.0) -> Job:
        deadline = time.monotonic() + timeout
        while True:
            job = await self.get(job_id)
            if job.is_finished:
                return job
            if time.monotonic() >= deadline:
                raise Timeout(f"job {job_id} still {job.status} after {timeout} s")
            await asyncio.sleep(min(poll_interval, max(deadline - time.monotonic(), 0.01)))

    async def metrics(self, job_id: str, *, kind: str | None = None, after: int = 0) -> list[Metric]:
        out: list[Metric] = []
        while True:
            page = await self._request("GET", f"/jobs/{job_id}/metrics", params=metric_params(kind, after, 5000))
            out.extend(Metric.model_validate(m) for m in page["data"])
            if page["next_after"] is None:
                return out
            after = page["next_after"]

    async def checkpoints(self, job_id: str) -> list[Checkpoint]:
        body = await self._request("GET", f"/jobs/{job_id}/checkpoints")
        return [Checkpoint.model_validate(c) for c in body["data"]]

    async def download_checkpoint(self, job_id: str, checkpoint: str = "best",
                                  path: str | Path | None = None) -> bytes:
        response = await self._request("GET", f"/jobs/{job_id}/checkpoints/{checkpoint}/download", raw=True)
        payload = self.verified_payload(response)
        if path is not None:
            Path(path).write_bytes(payload)
        return payload

    async def load_policy(self, job_id: str, checkpoint: str = "best"):
        from rltrain.policy import Policy

        return Policy.from_bytes(await self.download_checkpoint(job_id, checkpoint))

    async def predict(self, job_id: str, observations: list[Any], checkpoint: str = "best") -> list[Any]:
        body = {"observations": observations, "checkpoint": checkpoint}
        return (await self._request("POST", f"/jobs/{job_id}/predict", json=body))["actions"]

    async def policy_table(self, job_id: str) -> dict[str, Any]:
        return await self._request("GET", f"/jobs/{job_id}/policy")

    async def agents(self) -> list[dict[str, Any]]:
        return await self._request("GET", "/agents")

    async def envs(self) -> list[dict[str, Any]]:
        return await self._request("GET", "/envs")

    async def events(self, job_id: str, after: int = 0, *, reconnect: bool = True,
                     max_reconnects: int = 20) -> AsyncIterator[Event]:
        """Async iterator over the job's events; reconnects from the last ``seq`` after a drop."""
        from websockets.asyncio.client import connect
        from websockets.exceptions import (
            ConnectionClosed,
            ConnectionClosedOK,
            InvalidHandshake,
            InvalidStatus,
        )

        failures = 0
        while True:
            try:
                async with connect(self.events_url(job_id, after), additional_headers=self.headers,
                                   open_timeout=10) as ws:
                    failures = 0
                    async for message in ws:
                        event = Event.model_validate_json(message)
                        after = event.seq
                        yield event
                        if event.is_terminal:
                            return
                    return
            except ConnectionClosedOK as exc:
                error = self.not_found_on_close(job_id, exc.rcvd.code if exc.rcvd else None)
                if error:
                    raise error from None
                return
            except InvalidStatus as exc:
                raise self.handshake_error(exc.response.status_code, exc.response.body) from None
            except (ConnectionClosed, InvalidHandshake, OSError) as exc:
                if isinstance(exc, ConnectionClosed) and exc.rcvd is not None:
                    error = self.not_found_on_close(job_id, exc.rcvd.code)
                    if error:
                        raise error from None
                failures += 1
                if not reconnect or failures > max_reconnects:
                    raise TransportError(f"event stream of {job_id}: {exc}") from exc
                await asyncio.sleep(min(0.2 * 2**failures, 5.0))
