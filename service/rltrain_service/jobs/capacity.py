"""What a job needs from an executor, what an executor's nodes have, and whether one can give the other.

One place for placement: a job's ``resources`` (``spec.Resources``; memory defaults to the job's own
estimate) become a ``Need``; an executor describes its nodes as ``Node`` totals; ``missing`` says what a
node lacks for a need, in words. The claimers use it to skip a job no node can ever run (the job stays
queued, ``queued_reason`` saying why), the API to refuse such a job at submission (a 422 naming the
field) while some executor is live: each claimer renews its row in ``executors`` every
``REGISTER_SECONDS``, and a row older than ``LIVE_SECONDS`` counts as gone.
"""

from __future__ import annotations

import os
import socket
from dataclasses import asdict, dataclass
from datetime import timedelta
from enum import Enum
from typing import Any

from sqlalchemy import bindparam, delete, select

from rltrain_service.db.engine import Database
from rltrain_service.db.models import Executor, utcnow
from rltrain_service.errors import ValidationFailed
from rltrain_service.spec import JobSpec

#: How often a running claimer renews its row in ``executors``.
REGISTER_SECONDS = 10.0
#: A row not renewed for this long belongs to a claimer that is gone.
LIVE_SECONDS = 3 * REGISTER_SECONDS


@dataclass(frozen=True)
class Need:
    num_cpus: float
    num_gpus: float
    memory: int


@dataclass(frozen=True)
class Node:
    """One machine an executor can place jobs on, and its totals."""

    node_id: str
    num_cpus: float
    num_gpus: float
    memory: int


class Fit(Enum):
    NOW = "now"  # a node has it free now: claim it
    LATER = "later"  # a node has it, but it is taken: leave it queued, take the next
    NEVER = "never"  # no node has it: leave it queued, with the reason


@dataclass(frozen=True)
class Verdict:
    fit: Fit
    reason: str | None = None


NOW = Verdict(Fit.NOW)
LATER = Verdict(Fit.LATER)


def job_need(spec: JobSpec) -> Need:
    """What the job asks for; its memory, when not given, is its estimate (``jobs/resolve.estimate_job``)."""
    from rltrain_service.jobs.resolve import estimate_job

    memory = spec.resources.memory if spec.resources.memory is not None else estimate_job(spec).memory_bytes
    return Need(spec.resources.num_cpus, spec.resources.num_gpus, memory)


def _gib(n: float) -> str:
    return f"{n / 2**30:.2f} GiB"


def missing(need: Need, node: Node | Need) -> list[str]:
    """What ``node`` lacks for ``need``, in words ([] when it has all of it)."""
    return [words for _, words in _lacks(need, node)]


def _lacks(need: Need, node: Node | Need) -> list[tuple[str, str]]:
    """``(field, words)`` for each resource ``node`` lacks for ``need``, GPUs first."""
    lacks = []
    if need.num_gpus > node.num_gpus + 1e-9:
        lacks.append(("num_gpus", f"{need.num_gpus:g} GPUs (it has {node.num_gpus:g})"))
    if need.num_cpus > node.num_cpus + 1e-9:
        lacks.append(("num_cpus", f"{need.num_cpus:g} CPUs (it has {node.num_cpus:g})"))
    if need.memory > node.memory:
        lacks.append(("memory", f"{_gib(need.memory)} of memory (it has {_gib(node.memory)})"))
    return lacks


def never_reason(need: Need, nodes: list[Node], where: str) -> tuple[str, str] | None:
    """``(field, message)`` when no node in ``nodes`` could ever run a job with this need, naming what the
    closest node (the one that lacks the fewest resources; the largest of those) lacks; else None."""
    if not nodes or any(not _lacks(need, node) for node in nodes):
        return None
    closest = min(nodes, key=lambda n: (len(_lacks(need, n)), -n.num_gpus, -n.num_cpus, -n.memory))
    lacks = _lacks(need, closest)
    return lacks[0][0], (f"no node of {where} can run it: the job asks for {_describe(need)}; the closest node "
                         f"lacks {', '.join(words for _, words in lacks)}")


def _describe(need: Need) -> str:
    parts = [f"{need.num_cpus:g} CPUs"]
    if need.num_gpus:
        parts.append(f"{need.num_gpus:g} GPUs")
    return ", ".join([*parts, f"{_gib(need.memory)} of memory"])


def this_machine() -> Node:
    """This machine as one node: its cores, its CUDA devices, its physical memory."""
    cpus = float(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)
    memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") if hasattr(os, "sysconf") else 2**40
    return Node(socket.gethostname(), cpus, float(_cuda_devices()), int(memory))


def _cuda_devices() -> int:
    try:
        import torch

        return int(torch.cuda.device_count())
    except Exception:  # torch without CUDA support, or a broken driver: no GPU to give
        return 0


# --- the registry of live executors -------------------------------------------------------------------


def register_executor(db: Database, executor_id: str, kind: str, nodes: list[Node]) -> None:
    """Record (or renew) a running claimer and its nodes."""
    rows = [asdict(node) for node in nodes]
    with db.write() as session:
        row = session.get(Executor, executor_id)
        if row is None:
            session.add(Executor(id=executor_id, kind=kind, nodes=rows, seen_at=utcnow()))
        else:
            row.kind, row.nodes, row.seen_at = kind, rows, utcnow()


def unregister_executor(db: Database, executor_id: str) -> None:
    with db.write() as session:
        session.execute(delete(Executor).where(Executor.id == executor_id))


# Every submission runs it: built once, and read on a Core connection (no ORM session for two columns).
_LIVE_EXECUTORS = select(Executor.kind, Executor.nodes).where(Executor.seen_at >= bindparam("since"))


def live_nodes(db: Database) -> list[tuple[str, Node]]:
    """``(executor kind, node)`` for every node of every live executor (none: no claimer is running)."""
    since = utcnow() - timedelta(seconds=LIVE_SECONDS)
    with db.read_connection() as connection:
        rows = connection.execute(_LIVE_EXECUTORS, {"since": since}).all()
    return [(kind, Node(**node)) for kind, nodes in rows for node in nodes]


def check_placeable(db: Database, spec: JobSpec, field_prefix: list[str | int] | None = None) -> None:
    """Refuse (422, naming the resource) a job that no node of any live executor could ever run. With no
    executor running, accept it: one may start later, and its claimer says then why it waits."""
    nodes = [node for _, node in live_nodes(db)]
    reason = never_reason(job_need(spec), nodes, "the running executors")
    if reason is not None:
        field, message = reason
        raise ValidationFailed.at([*(field_prefix or []), "resources", field], message)


def need_from(data: dict[str, Any]) -> Need:
    """``job_need`` of a stored spec."""
    return job_need(JobSpec.model_validate(data))
