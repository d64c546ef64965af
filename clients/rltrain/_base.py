"""What ``Client`` and ``AsyncClient`` share, with no I/O: URLs, headers, bodies and response parsing."""

from __future__ import annotations

import os
from typing import Any
from urllib.parse import urlencode, urlsplit, urlunsplit

import httpx

from rltrain._errors import NotFound, RLTrainError, error_for

DEFAULT_API_URL = "http://127.0.0.1:8000"
API_PREFIX = "/api/v1"
WS_CLOSE_NOT_FOUND = 4404

SUBMIT_FIELDS = frozenset({
    "agent", "env", "env_kwargs", "hyperparameters", "total_timesteps", "total_episodes", "seed", "eval",
    "stop_on_eval_return", "checkpoint", "name", "tags", "priority",
})


class BaseClient:
    def __init__(self, base_url: str | None, api_key: str | None):
        self.base_url = (base_url or os.environ.get("RLTRAIN_API_URL") or DEFAULT_API_URL).rstrip("/")
        self.api_key = api_key if api_key is not None else os.environ.get("RLTRAIN_API_KEY")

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
        if code == WS_CLOSE_NOT_FOUND:
            return NotFound(404, "not_found", f"job '{job_id}' not found")
        return None


def metric_params(kind: str | None, after: int, limit: int) -> dict[str, Any]:
    params: dict[str, Any] = {"after": after, "limit": limit}
    if kind:
        params["kind"] = kind
    return params
