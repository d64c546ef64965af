"""The Ray executor: each claimed job trains in a Ray actor, on a node that has what its ``resources`` ask for.

rltrain keeps its own queue, leases and checkpoints; Ray only runs the attempts. The claimer
(``worker/runner.Worker``) takes a job from the queue when some node of the cluster has room for it
(``placement``: the node totals Ray reports, less what this claimer's actors hold), starts an actor with
the job's CPUs, GPUs and memory, and follows it on a thread of its own, so it keeps as many jobs in
flight as the cluster has room for. The actor runs the same attempt as a local worker
(``worker/attempt.run_attempt``: resume, heartbeats, metrics, checkpoints, the end status), writing to the
shared database itself: no shared filesystem is needed.

The database lease is the one recovery mechanism: actors are started with ``max_restarts=0`` and
``max_task_retries=0``, so Ray never runs an attempt again behind the lease's back. An actor whose node
dies stops heartbeating; its lease expires and the job resumes from its newest checkpoint wherever
the claimer places it next. Until Ray has started an actor, the claimer heartbeats its job (an actor
that no node starts within ``ray_placement_seconds`` is killed and its job handed back). Cancel and pause
reach the actor through the database, as on a local worker; one still training
``ray_stop_grace_seconds`` after the request is killed (``ray.kill``) and recorded by the claimer.

``ray`` is an optional dependency (the ``[ray]`` extra); nothing else imports this module.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select

from rltrain_service.db.engine import Database
from rltrain_service.db.faults import is_transient, public_reason
from rltrain_service.db.models import Job
from rltrain_service.jobs.capacity import LATER, NOW, Fit, Need, Node, Verdict, missing, need_from, never_reason
from rltrain_service.jobs.checkpoint_store import CheckpointStore
from rltrain_service.jobs.events import NewEvent
from rltrain_service.jobs.queue import Claim, LeaseLost, finish_job, heartbeat, load_claimed_job, record_runtime
from rltrain_service.jobs.status import JobStatus
from rltrain_service.settings import Settings
from rltrain_service.worker.attempt import Outcome

log = logging.getLogger("rltrain.ray")

#: Set to "0" for a cluster on loopback: Ray then keeps 127.0.0.1 instead of rewriting it to the host's
#: routable address (which a loopback-only cluster does not listen on).
RAY_LOOPBACK_VARIABLE = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
#: How long ``connect`` waits for the head's port to answer.
CONNECT_TIMEOUT_SECONDS = 5.0
#: How often the claimer re-reads the cluster's nodes.
NODES_REFRESH_SECONDS = 2.0
#: A warm actor that no job has reused for this long is ended, giving its node's resources back.
IDLE_ACTOR_SECONDS = 30.0
#: A node one of whose actors died is given no new job for this long (Ray may take longer than that to
#: declare a vanished node dead; an actor that died for another reason costs its node this long idle).
SUSPECT_NODE_SECONDS = 30.0


class RayUnavailable(Exception):
    """The Ray cluster cannot be reached (or ray is not installed): a message for the operator."""


def _host_port(address: str) -> tuple[str, int] | None:
    """The head's (host, port) in a ``host:port`` address; None for ``auto`` and ``ray://`` addresses."""
    if address == "auto" or "://" in address:
        return None
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise RayUnavailable(f"the Ray address '{address}' is not host:port, ray://host:port or auto")
    return host.strip("[]"), int(port)


def check_address(address: str | None) -> None:
    """Raise ``RayUnavailable`` unless something listens at the head's address (within a few seconds)."""
    if not address:
        raise RayUnavailable("the Ray executor needs the cluster's address: --ray-address or RLTRAIN_RAY_ADDRESS")
    target = _host_port(address)
    if target is None:
        return
    try:
        socket.create_connection(target, timeout=CONNECT_TIMEOUT_SECONDS).close()
    except OSError as exc:
        raise RayUnavailable(f"no Ray cluster answers at {address}: {exc.strerror or exc}") from None


def connect(address: str | None) -> None:
    """Connect this process to the cluster as its driver, or raise ``RayUnavailable`` saying why."""
    check_address(address)
    assert address is not None
    from rltrain_service.cli import is_loopback

    target = _host_port(address)
    if target is not None and is_loopback(target[0]):
        os.environ.setdefault(RAY_LOOPBACK_VARIABLE, "0")
    try:
        import ray
    except ImportError:
        raise RayUnavailable("the Ray executor needs ray: pip install 'rltrain-service[ray]'") from None
    try:
        ray.init(address=address, namespace="rltrain", ignore_reinit_error=True, log_to_driver=False,
                 logging_level=logging.WARNING)
    except Exception as exc:
        raise RayUnavailable(f"could not join the Ray cluster at {address}: {exc}") from None


class JobActor:
    """Attempts in a Ray worker process, one at a time: the same ``run_attempt`` a local worker runs. The
    claimer reuses a warm actor for the next job that asks for the same resources."""

    def __init__(self, settings_data: dict[str, Any]):
        threads = str(settings_data.get("torch_threads", 1))
        for variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ[variable] = threads
        import torch

        from rltrain_service.jobs.checkpoint_store import checkpoint_store
        from rltrain_service.settings import load_plugins

        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
        self.settings = Settings(**settings_data)
        torch.set_num_threads(self.settings.torch_threads)
        load_plugins(self.settings)
        self.db = Database.for_settings(self.settings)
        self.store = checkpoint_store(self.db)
        self.shutdown = threading.Event()
        if self.settings.warm_up:  # as a local worker does: the first job runs at speed
            from rltrain_service.worker.warmup import warm_up

            warm_up()

    def where(self) -> dict[str, Any]:
        import ray

        return {"node_id": ray.get_runtime_context().get_node_id(), "host": socket.gethostname(), "pid": os.getpid()}

    def run(self, claim: Claim) -> Outcome:
        from rltrain_service.worker.attempt import run_attempt, run_packed_attempt

        if claim.packed:
            return run_packed_attempt(self.db, self.store, self.settings, [claim, *claim.packed], self.shutdown)[0]
        return run_attempt(self.db, self.store, self.settings, claim, self.shutdown)

    def stop(self) -> None:
        """Checkpoint and hand the job back, as a local worker does on SIGTERM."""
        self.shutdown.set()


@dataclass
class _Running:
    claim: Claim
    need: Need
    node_id: str  # where it runs, once Ray has started it; until then, where the claimer expects it
    actor: Any = None
    thread: threading.Thread | None = None
    stop_asked_at: float | None = None
    stopping: bool = False  # asked to hand its job back (the claimer is stopping)
    where: dict[str, Any] | None = None  # the actor's node, host and pid, once it has started


@dataclass
class _Idle:
    """A warm actor between jobs: it still holds its resources on its node."""

    actor: Any
    need: Need
    node_id: str
    where: dict[str, Any]
    since: float


class RayExecutor:
    kind = "ray"

    def __init__(self, db: Database, store: CheckpointStore, settings: Settings, shutdown: threading.Event,
                 on_room: Callable[[], None] | None = None):
        connect(settings.ray_address)
        self.on_room = on_room  # called when an actor is done with its job: the claimer may take the next
        import ray

        self.ray = ray
        self.db, self.store, self.settings, self.shutdown = db, store, settings, shutdown
        self.address = settings.ray_address
        self.actor_class = ray.remote(JobActor)
        self.settings_data = settings.model_dump(mode="json")
        self._lock = threading.Lock()
        self._running: dict[str, _Running] = {}
        self._idle: list[_Idle] = []
        self._nodes: list[Node] = []
        self._nodes_at = 0.0
        self._suspect: dict[str, float] = {}  # node id -> when one of its actors died

    # --- where jobs fit -------------------------------------------------------------------------------

    def nodes(self) -> list[Node]:
        """The cluster's live nodes, less those whose actors died a moment ago."""
        now = time.monotonic()
        if not self._nodes or now - self._nodes_at >= NODES_REFRESH_SECONDS:
            self._nodes = [Node(node["NodeID"], float(node["Resources"].get("CPU", 0.0)),
                                float(node["Resources"].get("GPU", 0.0)), int(node["Resources"].get("memory", 0)))
                           for node in self.ray.nodes() if node.get("Alive")]
            self._nodes_at = now
        with self._lock:
            self._suspect = {n: t for n, t in self._suspect.items() if now - t < SUSPECT_NODE_SECONDS}
            suspect = set(self._suspect)
        return [node for node in self._nodes if node.node_id not in suspect]

    def _actor_died(self, run: _Running) -> None:
        if run.node_id:
            with self._lock:
                self._suspect[run.node_id] = time.monotonic()

    def _free(self, nodes: list[Node]) -> list[Need]:
        """Each node's totals less what this claimer's busy actors on it hold (an idle one gives its room
        to the next job: reused, or ended first)."""
        with self._lock:
            running = list(self._running.values())
        free = []
        for node in nodes:
            held = [r.need for r in running if r.node_id == node.node_id]
            free.append(Need(node.num_cpus - sum(n.num_cpus for n in held),
                             node.num_gpus - sum(n.num_gpus for n in held),
                             node.memory - sum(n.memory for n in held)))
        return free

    def _node_with_room(self, need: Need) -> str | None:
        nodes = self.nodes()
        for node, free in zip(nodes, self._free(nodes), strict=True):
            if not missing(need, free):
                return node.node_id
        return None

    def placement(self, spec: dict[str, Any]) -> Verdict:
        need = need_from(spec)
        never = never_reason(need, self.nodes(), f"the Ray cluster at {self.address}")
        if never is not None:
            return Verdict(Fit.NEVER, never[1])
        if not self.nodes():
            return Verdict(Fit.NEVER, f"the Ray cluster at {self.address} has no live node")
        return NOW if self._node_with_room(need) is not None else LATER

    def has_room(self) -> bool:
        self._end_idle(lambda idle: time.monotonic() - idle.since > IDLE_ACTOR_SECONDS)
        return not self.shutdown.is_set() and any(free.num_cpus > 1e-9 for free in self._free(self.nodes()))

    # --- warm actors between jobs ---------------------------------------------------------------------

    def _end_idle(self, which: Any) -> None:
        with self._lock:
            ending = [idle for idle in self._idle if which(idle)]
            self._idle = [idle for idle in self._idle if idle not in ending]
        for idle in ending:
            self._kill(idle.actor)

    def _take_idle(self, need: Need) -> _Idle | None:
        """A warm actor that holds at least what the job needs (the smallest such), if there is one; else
        the idle ones are ended, so that Ray can give their room to the new actor."""
        alive = {node.node_id for node in self.nodes()}
        with self._lock:
            fitting = [idle for idle in self._idle if idle.node_id in alive and not missing(need, idle.need)]
            match = min(fitting, key=lambda i: (i.need.num_gpus, i.need.num_cpus, i.need.memory), default=None)
            if match is not None:
                self._idle.remove(match)
        if match is None:
            self._end_idle(lambda idle: True)
        return match

    # --- running them ---------------------------------------------------------------------------------

    def run(self, claim: Claim) -> Outcome | None:
        job = load_claimed_job(self.db, claim)
        try:
            need = need_from(job.spec)
        except Exception as exc:
            for c in (claim, *claim.packed):
                finish_job(self.db, self.store, c, JobStatus.FAILED, error_code="training_error",
                           error_message=f"the job cannot be placed: {public_reason(exc)}")
            return Outcome(claim.job_id, JobStatus.FAILED, error_code="training_error")
        run = _Running(claim, need, self._node_with_room(need) or "")
        warm = self._take_idle(need)
        if warm is not None:  # it holds what it was started with: that is what the job now holds
            run.actor, run.node_id, run.where, run.need = warm.actor, warm.node_id, warm.where, warm.need
        else:
            # Ray never restarts it nor retries its calls: the lease is the one recovery mechanism. A second
            # thread of the actor takes stop() while run() trains. It goes to the node this claimer counted
            # it against (where it has room), unless Ray finds that node cannot start it, so that the
            # count stays true; Ray holds the resources on whichever node starts it.
            from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

            strategy = NodeAffinitySchedulingStrategy(run.node_id, soft=True) if run.node_id else "DEFAULT"
            run.actor = self.actor_class.options(num_cpus=need.num_cpus, num_gpus=need.num_gpus,
                                                 memory=need.memory, max_restarts=0, max_task_retries=0,
                                                 max_concurrency=2, scheduling_strategy=strategy,
                                                 ).remote(self.settings_data)
        run.thread = threading.Thread(target=self._follow, args=(run,), name=f"ray-{claim.job_id}", daemon=True)
        with self._lock:
            self._running[claim.job_id] = run
        run.thread.start()
        return None

    def _follow(self, run: _Running) -> None:
        reusable = False
        try:
            reusable = self._placed(run) and self._watch(run)
        except Exception:
            log.exception("job %s: following its Ray actor failed; its lease will requeue it", run.claim.job_id)
        finally:
            self._release(run, reusable)

    def _release(self, run: _Running, reusable: bool) -> None:
        """The job is done with its actor: keep it warm for the next job that asks for the same, or end it."""
        with self._lock:
            self._running.pop(run.claim.job_id, None)
            keep = reusable and run.where is not None and not self.shutdown.is_set()
            if keep:
                assert run.where is not None
                self._idle.append(_Idle(run.actor, run.need, run.node_id, run.where, time.monotonic()))
        if not keep:
            self._kill(run.actor)
        if self.on_room is not None:
            self.on_room()

    def _placed(self, run: _Running) -> bool:
        """Wait until Ray starts the actor, heartbeating the job meanwhile; record its node. False: the job
        was handed back (shutdown, or no node started it in time) or its lease lost."""
        ray, claim = self.ray, run.claim
        if run.where is not None:  # a warm actor, reused
            return self._record_node(run, run.where)
        ready = run.actor.where.remote()
        deadline = time.monotonic() + self.settings.ray_placement_seconds
        while not ray.wait([ready], timeout=self.settings.heartbeat_interval)[0]:
            if self.shutdown.is_set():
                self._hand_back(run, "the claimer is stopping")
                return False
            if time.monotonic() > deadline:
                self._hand_back(run, f"no Ray node started it within {self.settings.ray_placement_seconds:g} s")
                return False
            try:
                replies = [heartbeat(self.db, c, self.settings.lease_seconds) for c in (claim, *claim.packed)]
            except LeaseLost:
                return False
            except Exception as exc:
                if not is_transient(exc):
                    raise
                continue
            if not claim.packed and (replies[0].cancel_requested or replies[0].pause_requested):
                # Asked to stop before its actor has started (a new actor loads torch: seconds): nothing
                # of this attempt to checkpoint, so it stops now rather than once the actor trains.
                self._stop_now(run, cancel=replies[0].cancel_requested)
                return False
        try:
            where = ray.get(ready)
        except ray.exceptions.RayError as exc:  # it never ran: the job goes back at once
            self._actor_died(run)
            self._hand_back(run, f"its Ray actor did not start ({type(exc).__name__})")
            return False
        return self._record_node(run, where)

    def _record_node(self, run: _Running, where: dict[str, Any]) -> bool:
        run.node_id, run.where = where["node_id"], where
        try:
            for c in (run.claim, *run.claim.packed):
                record_runtime(self.db, c, {"executor": "ray", "node": where})
        except LeaseLost:
            return False
        log.info("job %s runs on Ray node %s (pid %s)", run.claim.job_id, where["node_id"][:12], where["pid"])
        return True

    def _watch(self, run: _Running) -> bool:
        """Wait for the attempt to end; kill an actor that outlives a cancel or pause by the grace period.
        True: the attempt ended by itself, and the actor may train the next job."""
        ray, claim = self.ray, run.claim
        result = run.actor.run.remote(claim)
        while True:
            done, _ = ray.wait([result], timeout=1.0)
            if done:
                try:
                    outcome = ray.get(result)
                    log.info("job %s: %s", claim.job_id, outcome.status.value if outcome.status else "lease lost")
                except ray.exceptions.RayError as exc:  # its node or process died: the lease takes over
                    log.warning("job %s: its Ray actor died (%s); its lease will requeue it", claim.job_id,
                                type(exc).__name__)
                    self._actor_died(run)
                    return False
                return not run.stopping
            if self.shutdown.is_set():
                if not run.stopping:
                    run.actor.stop.remote()
                    run.stopping = True
                continue
            if not claim.packed and self._stop_overdue(run):
                return False

    def _stop_overdue(self, run: _Running) -> bool:
        """True once the job was asked to cancel or pause ``ray_stop_grace_seconds`` ago and still trains: the
        actor is killed and the claimer records the stop (under the claim's lease)."""
        try:
            with self.db.read() as session:
                row = session.execute(select(Job.cancel_requested, Job.pause_requested)
                                      .where(Job.id == run.claim.job_id)).first()
        except Exception as exc:
            if not is_transient(exc):
                raise
            return False
        if row is None or not (row[0] or row[1]):
            return False
        now = time.monotonic()
        if run.stop_asked_at is None:
            run.stop_asked_at = now
        if now - run.stop_asked_at < self.settings.ray_stop_grace_seconds:
            return False
        note = NewEvent("log", {"level": "warning", "message": f"the job did not stop within "
                                f"{self.settings.ray_stop_grace_seconds:g} s of the request; its Ray actor was killed"})
        self._stop_now(run, cancel=bool(row[0]), events_before=[note])
        return True

    def _stop_now(self, run: _Running, *, cancel: bool, events_before: list[NewEvent] | None = None) -> None:
        """Kill the job's actor and record it cancelled (or paused) under the claim's lease."""
        self._kill(run.actor)
        status = JobStatus.CANCELLED if cancel else JobStatus.PAUSED
        try:
            finish_job(self.db, self.store, run.claim, status, events_before=events_before or [])
        except LeaseLost:
            pass  # it ended by itself meanwhile

    def _hand_back(self, run: _Running, why: str) -> None:
        self._kill(run.actor)
        for c in (run.claim, *run.claim.packed):
            note = NewEvent("log", {"level": "warning", "message": f"{why}; the job goes back to the queue"})
            try:
                finish_job(self.db, self.store, c, JobStatus.QUEUED, events_before=[note])
            except LeaseLost:
                pass
            except Exception as exc:  # its lease will requeue it
                log.warning("job %s: could not hand it back (%s)", c.job_id, public_reason(exc))

    def _kill(self, actor: Any) -> None:
        try:
            self.ray.kill(actor, no_restart=True)
        except Exception:  # already gone
            pass

    def close(self, timeout: float = 25.0) -> None:
        """Ask every actor to checkpoint and hand its job back; kill those that have not after ``timeout``."""
        with self._lock:
            running = list(self._running.values())
        for run in running:
            try:
                run.actor.stop.remote()
                run.stopping = True
            except Exception:
                pass
        deadline = time.monotonic() + timeout
        for run in running:
            if run.thread is not None:
                run.thread.join(max(deadline - time.monotonic(), 0.1))
        for run in running:
            self._kill(run.actor)
        self._end_idle(lambda idle: True)
        self.ray.shutdown()
