"""The service's domain errors. The API renders each as ``{"error": {"code", "message", "detail"}}``
with the class's HTTP status, in one exception handler.

    ServiceError
    ├── Unauthorized        401 unauthorized
    ├── NotFound            404 not_found
    ├── Conflict            409 conflict
    ├── PayloadTooLarge     413 payload_too_large
    ├── ValidationFailed    422 validation_failed
    └── RateLimited         429 rate_limited (with Retry-After)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any


class ServiceError(Exception):
    code = "error"
    status_code = 400

    def __init__(self, message: str, detail: Any = None, headers: dict[str, str] | None = None):
        super().__init__(message)
        self.message = message
        self.detail = detail
        self.headers = headers


class Unauthorized(ServiceError):
    code = "unauthorized"
    status_code = 401

    def __init__(self, message: str = "a valid API key is required (Authorization: Bearer <key>)"):
        super().__init__(message, headers={"WWW-Authenticate": "Bearer"})


class RateLimited(ServiceError):
    code = "rate_limited"
    status_code = 429

    def __init__(self, message: str, retry_after: int):
        super().__init__(message, detail={"retry_after": retry_after}, headers={"Retry-After": str(retry_after)})


class NotFound(ServiceError):
    code = "not_found"
    status_code = 404


class Conflict(ServiceError):
    code = "conflict"
    status_code = 409


class PayloadTooLarge(ServiceError):
    code = "payload_too_large"
    status_code = 413


class ValidationFailed(ServiceError):
    """A request that is well-formed JSON but not a valid job; ``detail`` lists each problem."""

    code = "validation_failed"
    status_code = 422

    @classmethod
    def at(cls, loc: list[str | int], message: str) -> ValidationFailed:
        where = ".".join(str(p) for p in loc)
        return cls(f"{where}: {message}", detail=[{"loc": loc, "msg": message}])

    def under(self, *prefix: str | int) -> ValidationFailed:
        """The same problems, located inside ``prefix`` (a job spec checked as the ``job`` of a group)."""
        detail = [{**d, "loc": [*prefix, *d.get("loc", [])]} for d in self.detail or []]
        message = "; ".join(f"{'.'.join(str(p) for p in d['loc'])}: {d.get('msg', 'invalid')}" for d in detail)
        return ValidationFailed(message or self.message, detail=detail)


def describe_pydantic_errors(errors: Sequence[Mapping[str, Any]], prefix: list[str | int]) -> ValidationFailed:
    """Turn pydantic's error list into one ValidationFailed whose message names every bad field."""
    detail = []
    parts = []
    for err in errors:
        loc = [*prefix, *[p for p in err.get("loc", ()) if p != "body"]]
        msg = err.get("msg", "invalid")
        if err.get("type") == "extra_forbidden":
            msg = "unknown field"
        elif err.get("type") == "json_invalid":
            loc, msg = ["body"], f"invalid JSON ({msg})"
        where = ".".join(str(p) for p in loc) or "body"
        detail.append({"loc": loc, "msg": msg, "type": err.get("type")})
        parts.append(f"{where}: {msg}")
    return ValidationFailed("; ".join(parts) or "invalid request", detail=detail)
