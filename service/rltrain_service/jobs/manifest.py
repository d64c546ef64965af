"""A job's manifest: everything needed to train it again, the same way, and where it trained.

``job`` is the resolved spec as a ``POST /jobs`` body (every default filled in, the seed included), so
that submitting it again on the same machine gives the same metric stream, apart from what measures
wall time (``eval_seconds``, steps per second) (``tests/test_clone.py``);
``versions`` and ``device`` are where the latest attempt trained (``jobs.runtime``, written by its
worker), null until a worker claims the job. The API shows it in ``JobPublic.manifest`` and every
checkpoint carries it in its metadata.
"""

from __future__ import annotations

from typing import Any

from rltrain_service import __version__
from rltrain_service.spec import JobCreate

#: Fields of a resolved spec that a request does not take (the server fills them in again).
DERIVED = frozenset({"solved_return"})


def job_request(spec: dict[str, Any]) -> dict[str, Any]:
    """The ``POST /jobs`` body that resolves to this stored spec again."""
    return {name: value for name, value in spec.items() if name in JobCreate.model_fields and name not in DERIVED}


def job_manifest(spec: dict[str, Any], runtime: dict[str, Any] | None) -> dict[str, Any]:
    versions = (runtime or {}).get("versions")
    return {
        "job": job_request(spec),
        "seed": spec["seed"],
        "versions": versions,
        "device": (runtime or {}).get("device"),
        "service_version": (versions or {}).get("rltrain", __version__),
        # The jobs of its packed group it trained with last (agents/packed.py); [] when it trained alone.
        "packed_with": (runtime or {}).get("packed_with", []),
        "executor": (runtime or {}).get("executor", "local" if runtime else None),
        "node": (runtime or {}).get("node"),
    }


#: Options that a clone's overrides merge into key by key; the others replace the original's.
MERGED = ("hyperparameters", "env_kwargs", "eval", "checkpoint")


def cloned_request(spec: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """The ``POST /jobs`` body of a clone of the job with this stored spec."""
    request = job_request(spec)
    for name, value in overrides.items():
        if name in MERGED and isinstance(value, dict) and isinstance(request.get(name), dict):
            request[name] = {**request[name], **value}
        else:
            request[name] = value
    return request
