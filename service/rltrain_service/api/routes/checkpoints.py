"""Checkpoints of a job, and acting with them: download, predict, and the tabular policy."""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Query, Request, Response
from gymnasium import spaces

from rltrain.checkpoint import CheckpointFile, read_checkpoint
from rltrain.policy import Policy
from rltrain_service.api.deps import DatabaseDep, PrincipalDep, SettingsDep
from rltrain_service.api.openapi import WITH_BODY, errors
from rltrain_service.api.policy_cache import PolicyCache
from rltrain_service.db.engine import Database
from rltrain_service.db.models import Checkpoint
from rltrain_service.envs.catalog import env_spaces
from rltrain_service.envs.gridworld import ACTION_NAMES
from rltrain_service.errors import Conflict, ValidationFailed
from rltrain_service.jobs import store
from rltrain_service.jobs.views import checkpoint_public
from rltrain_service.schemas import CheckpointsPublic, PolicyTable, PredictRequest, PredictResponse

router = APIRouter(prefix="/jobs/{job_id}", tags=["checkpoints"])


def load_policy(request: Request, db: Database, job_id: str, ref: str, owner: str) -> tuple[str, Policy]:
    """The policy of the checkpoint ``ref`` stands for (the first intact one), from the API's cache when
    it is there (``policy_cache.py``)."""
    cache: PolicyCache[Policy] = request.app.state.policy_cache

    def parse(checkpoint: Checkpoint) -> tuple[str, Policy]:
        def load(_: str) -> tuple[Policy, int]:
            policy = Policy.from_bytes(store.checkpoint_bytes(db, checkpoint))
            return policy, policy.nbytes

        return checkpoint.id, cache.get(checkpoint.id, load)

    return store.first_intact(store.checkpoint_candidates(db, job_id, ref, owner), parse)


@router.get("/checkpoints", response_model=CheckpointsPublic, responses=errors(404))
def list_checkpoints(job_id: str, db: DatabaseDep, principal: PrincipalDep) -> dict:
    return {"data": [checkpoint_public(c) for c in store.list_checkpoints(db, job_id, principal.user)]}


@router.get(
    "/checkpoints/{checkpoint_id}/download",
    response_class=Response,
    responses={200: {"content": {"application/octet-stream": {}}, "description": "The checkpoint file."},
               **errors(404, 409)},
)
def download_checkpoint(job_id: str, checkpoint_id: str, db: DatabaseDep, principal: PrincipalDep) -> Response:
    """The checkpoint file (safetensors with JSON metadata); ``checkpoint_id`` may be ``best`` or ``latest``,
    which fall back to the next intact checkpoint when theirs is corrupt (409 when none is intact)."""
    checkpoint, payload = store.first_intact(store.checkpoint_candidates(db, job_id, checkpoint_id, principal.user),
                                             lambda c: (c, store.checkpoint_bytes(db, c)))
    headers = {
        "Content-Disposition": f'attachment; filename="{job_id}-{checkpoint.id}.safetensors"',
        "X-Checkpoint-Id": checkpoint.id,
        "X-Checkpoint-Sha256": checkpoint.sha256,
    }
    return Response(payload, media_type="application/octet-stream", headers=headers)


def _check_observation(space: spaces.Space, obs: Any, index: int) -> Any:
    where: list[str | int] = ["observations", index]
    if isinstance(space, spaces.Discrete):
        if isinstance(obs, bool) or not isinstance(obs, int):
            raise ValidationFailed.at(where, f"expected an integer observation, got {type(obs).__name__}")
        if not space.start <= obs < space.start + space.n:
            raise ValidationFailed.at(where, f"{obs} is outside {space}")
        return obs
    try:
        array = np.asarray(obs, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValidationFailed.at(where, "expected a list of numbers") from None
    if array.shape != space.shape:
        raise ValidationFailed.at(where, f"expected shape {list(space.shape or ())}, got {list(array.shape)}")
    if not np.all(np.isfinite(array)):
        raise ValidationFailed.at(where, "observations must be finite numbers")
    return array


@router.post("/predict", response_model=PredictResponse, responses={**WITH_BODY, **errors(404, 409)})
def predict(job_id: str, body: PredictRequest, db: DatabaseDep, settings: SettingsDep,
            principal: PrincipalDep, request: Request) -> dict:
    """Greedy actions of a checkpoint's policy for a batch of observations."""
    if len(body.observations) > settings.max_predict_observations:
        raise ValidationFailed.at(["observations"], f"at most {settings.max_predict_observations} per request")
    job = store.get_job(db, job_id, principal.user)
    observation_space, _ = env_spaces(job.env, job.spec["env_kwargs"])
    observations = [_check_observation(observation_space, o, i) for i, o in enumerate(body.observations)]
    checkpoint_id, policy = load_policy(request, db, job_id, body.checkpoint, principal.user)
    return {"actions": policy.act_batch(observations), "checkpoint_id": checkpoint_id}


@router.get("/policy", response_model=PolicyTable, responses=errors(404, 409))
def tabular_policy(job_id: str, db: DatabaseDep, principal: PrincipalDep, request: Request,
                   checkpoint: Annotated[str, Query(max_length=40)] = "best") -> dict:
    """A tabular agent's Q-table and greedy action per state; GridWorld also as a grid of action names."""
    job = store.get_job(db, job_id, principal.user)
    checkpoint_id, policy = load_policy(request, db, job_id, checkpoint, principal.user)
    if policy.spec.get("type") != "q_table":
        raise Conflict(f"agent '{job.agent}' is not tabular; use POST /jobs/{job_id}/predict instead")
    table = np.asarray(policy.table)
    greedy = [int(a) for a in table.argmax(axis=1)]
    grid = None
    if job.env == "GridWorld-v0":
        size = int(job.spec["env_kwargs"].get("size", 4))
        grid = [["goal" if (r, c) == (size - 1, size - 1) else ACTION_NAMES[greedy[r * size + c]]
                 for c in range(size)] for r in range(size)]
    return {"checkpoint_id": checkpoint_id, "q_values": table.tolist(), "greedy_actions": greedy, "grid": grid}



@router.get(
    "/checkpoints/{checkpoint_id}/onnx",
    response_class=Response,
    responses={200: {"content": {"application/octet-stream": {}},
                     "description": "The checkpoint's deterministic policy as an ONNX model."}, **errors(404, 409)},
)
def export_onnx(job_id: str, checkpoint_id: str, db: DatabaseDep, principal: PrincipalDep) -> Response:
    """The checkpoint's greedy policy as an ONNX model (``best`` / ``latest`` fall back like downloads):
    input ``observation``, outputs ``action`` and ``values``; spaces and versions in its metadata. A
    tabular policy answers 409 (its export is ``GET /jobs/{id}/policy``)."""
    job = store.get_job(db, job_id, principal.user)

    def read(checkpoint: Checkpoint) -> tuple[Checkpoint, CheckpointFile]:
        return checkpoint, read_checkpoint(store.checkpoint_bytes(db, checkpoint))

    checkpoint, parsed = store.first_intact(store.checkpoint_candidates(db, job_id, checkpoint_id, principal.user),
                                            read)
    # Imported here: onnx (with ml_dtypes) costs every API process a second of start-up and its memory,
    # for a request few make (tests/test_startup.py).
    from rltrain_service.exports.onnx_policy import policy_onnx

    model = policy_onnx(Policy(parsed.tensors, parsed.metadata), parsed.tensors, job_id=job_id,
                        checkpoint_id=checkpoint.id, timestep=checkpoint.timestep, env_kwargs=job.spec["env_kwargs"])
    headers = {"Content-Disposition": f'attachment; filename="{job_id}-{checkpoint.id}.onnx"',
               "X-Checkpoint-Id": checkpoint.id}
    return Response(model, media_type="application/octet-stream", headers=headers)
