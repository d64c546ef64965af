"""The SDK's exceptions, all under one base class.

    RLTrainError
    ├── TransportError          the server could not be reached, or the connection broke
    ├── Timeout                 wait() ran out of time
    ├── MissingExtra            a feature needs an optional extra that is not installed
    └── APIError                the server answered with an error ({"error": {...}})
        ├── BadRequest          400 and other 4xx without a class of their own
        ├── Unauthorized        401
        ├── NotFound            404
        ├── Conflict            409
        ├── PayloadTooLarge     413
        ├── ValidationFailed    422
        ├── RateLimited         429
        └── ServerError         5xx
"""

from __future__ import annotations

from typing import Any


class RLTrainError(Exception):
    """Base of every error the SDK raises."""


class TransportError(RLTrainError):
    """The request did not get an answer: connection refused, reset, or timed out."""


class Timeout(RLTrainError):
    """A wait ran past its deadline."""


class MissingExtra(RLTrainError, ImportError):
    """A feature needs packages of an optional extra: ``pip install 'rltrain[<extra>]'``."""

    def __init__(self, feature: str, extra: str, missing: str):
        super().__init__(f"{feature} needs the '{extra}' extra ({missing} is not installed): "
                         f"pip install 'rltrain[{extra}]'")
        self.extra = extra
        self.missing = missing


class APIError(RLTrainError):
    """The server answered with an error body; ``code``, ``message`` and ``detail`` are its fields."""

    def __init__(self, status_code: int, code: str, message: str, detail: Any = None):
        super().__init__(f"{status_code} {code}: {message}")
        self.status_code = status_code
        self.code = code
        self.message = message
        self.detail = detail


class BadRequest(APIError):
    pass


class Unauthorized(APIError):
    pass


class NotFound(APIError):
    pass


class Conflict(APIError):
    pass


class PayloadTooLarge(APIError):
    pass


class ValidationFailed(APIError):
    pass


class RateLimited(APIError):
    pass


class ServerError(APIError):
    pass


_BY_STATUS: dict[int, type[APIError]] = {
    401: Unauthorized,
    404: NotFound,
    409: Conflict,
    413: PayloadTooLarge,
    422: ValidationFailed,
    429: RateLimited,
}


def error_for(status_code: int, body: Any) -> APIError:
    """The typed exception for an error response."""
    error = body.get("error") if isinstance(body, dict) else None
    if not isinstance(error, dict):
        error = {"code": "http_error", "message": str(body)[:500]}
    cls = _BY_STATUS.get(status_code) or (ServerError if status_code >= 500 else BadRequest)
    return cls(status_code, str(error.get("code", "error")), str(error.get("message", "")), error.get("detail"))
