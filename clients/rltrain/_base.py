"""What ``Client`` and ``AsyncClient`` share, with no I/O: URLs, headers, bodies and response parsing."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any
from urllib.parse import urlencode, urlsplit, urlunsplit

import httpx

from rltrain._errors import NotFound, RLTrainError, TransportError, Unauthorized, error_for

DEFAULT_API_URL = "http://127.0.0.1:8000"
API_PREFIX = "/api/v1"
WS_CLOSE_UNAUTHORIZED = 4401
WS_CLOSE_NOT_FOUND = 4404

SUBMIT_FIELDS = frozenset({
    "agent", "env", "env_kwargs", "hyperparameters", "total_timesteps", "total_episodes", "seed", "eval",
    "stop_on_eval_return", "checkpoint", "name", "tags", "priority",
})


RETRY_STATUSES = frozenset({429, 502, 503, 504})


class BaseClient:
    def __init__(self, base_url: str | None, api_key: str | None, max_retries: int = 5):
        self.max_retries = max_retries
        self.base_url = (base_url or os.environ.get("RLTRAIN_API_URL") or DEFAULT_API_URL).rstrip("/")
        self.api_key = api_key if api_key is not None else discover_api_key()

    @staticmethod
    def backoff(attempt: int, retry_after: str | None) -> float:
        """Seconds before retry ``attempt``: the server's Retry-After when it gave one, else exponential."""
        if retry_after and retry_after.isdigit():
            return min(float(retry_after), 60.0)
        return min(0.2 * 2**attempt, 5.0)

    @property
    def headers(self) -> dict[str, str]:
        headers = {"User-Agent": "rltrain-sdk/0.1"}
        if self.api_key:
            headers["Authorization"] = f"Bearer {self.api_key}"
        return headers

    @staticmethod
    def submit_body(fields: dict[str, Any]) -> dict[str, Any]:
        unknown = set(fields) - SUBMIT_FIELDS
        if unknown:
            raise TypeError(f"submit() got unexpected fields: {', '.join(sorted(unknown))}")
        return {k: v for k, v in fields.items() if v is not None}

    def events_url(self, job_id: str, after: int) -> str:
        parts = urlsplit(self.base_url)
        scheme = "wss" if parts.scheme == "https" else "ws"
        path = f"{parts.path}{API_PREFIX}/jobs/{job_id}/events"
        return urlunsplit((scheme, parts.netloc, path, urlencode({"after": after}), ""))

    @staticmethod
    def verified_payload(response: httpx.Response) -> bytes:
        """A downloaded checkpoint's bytes, checked against the sha256 the server recorded for it."""
        import hashlib

        expected = response.headers.get("x-checkpoint-sha256")
        if expected and hashlib.sha256(response.content).hexdigest() != expected:
            raise TransportError("downloaded checkpoint does not match its sha256; the transfer was corrupted")
        return response.content

    @staticmethod
    def parse(response: httpx.Response) -> Any:
        """The JSON body of a success, or the typed error of a failure."""
        if response.is_success:
            if response.headers.get("content-type", "").startswith("application/json"):
                return response.json()
            return response.content
        try:
            body = response.json()
        except ValueError:
            body = response.text
        raise error_for(response.status_code, body)

    @staticmethod
    def handshake_error(status_code: int, body: bytes | None) -> RLTrainError:
        import json

        try:
            parsed: Any = json.loads(body or b"")
        except ValueError:
            parsed = (body or b"").decode(errors="replace")
        return error_for(status_code, parsed)

    @staticmethod
    def not_found_on_close(job_id: str, code: int | None) -> RLTrainError | None:
        """The error a refusing close code stands for, or None."""
        if code == WS_CLOSE_NOT_FOUND:
            return NotFound(404, "not_found", f"job '{job_id}' not found")
        if code == WS_CLOSE_UNAUTHORIZED:
            return Unauthorized(401, "unauthorized", "a valid API key is required")
        return None


def discover_api_key() -> str | None:
    """``RLTRAIN_API_KEY``, else the key ``rltrain serve`` saved in the data dir on this machine."""
    key = os.environ.get("RLTRAIN_API_KEY")
    if key:
        return key
    path = Path(os.environ.get("RLTRAIN_DATA_DIR") or "./rltrain-data") / "api_key"
    try:
        return path.read_text().strip() or None
    except OSError:
        return None


def metric_params(kind: str | None, after: int, limit: int) -> dict[str, Any]:
    params: dict[str, Any] = {"after": after, "limit": limit}
    if kind:
        params["kind"] = kind
    return params
