"""Settings, from ``RLTRAIN_*`` environment variables (and CLI flags where the CLI offers them)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from rltrain.paths import KEY_FILE_NAME, default_data_dir
from rltrain_service.db import defaults as db_defaults

#: The shortest operator key ``serve`` accepts (the keys it creates are 47 characters).
MIN_OPERATOR_KEY_LENGTH = 32
#: A lease must outlast this many heartbeats: one late beat must never cost a worker its job.
MIN_HEARTBEATS_PER_LEASE = 4
#: A running job whose last heartbeat is this many heartbeat intervals old is shown ``stale_since``.
STALE_HEARTBEATS = 5


class Settings(BaseSettings):
    """Every interval and limit of the service. Nothing here is read at import time."""

    model_config = SettingsConfigDict(env_prefix="RLTRAIN_", extra="ignore")

    data_dir: Path = Field(
        default_factory=default_data_dir,
        description="Where the SQLite database and the first API key live; default the per-user data dir "
                    "(~/.local/share/rltrain on Linux), whatever the current directory.",
    )
    database_url: str | None = Field(
        None,
        description="SQLAlchemy URL; default sqlite:///<data_dir>/rltrain.db; postgresql+psycopg://... to scale out.",
    )
    db_pool_size: int = Field(
        db_defaults.POOL_SIZE, ge=1, le=1000,
        description="PostgreSQL: connections each process's main pool keeps open (an API process's event loop "
                    "keeps twice as many); see README 'Connections'.",
    )
    db_max_overflow: int = Field(
        db_defaults.MAX_OVERFLOW, ge=0, le=1000,
        description="PostgreSQL: connections each of a process's pools may open beyond its size under load.",
    )
    database_lock_timeout: float = Field(
        db_defaults.LOCK_TIMEOUT, gt=0, le=600,
        description="Seconds a SQLite write waits for another process's lock; past it the write counts as a "
                    "transient fault (workers retry it, the API answers 503 with Retry-After).",
    )
    host: str = "127.0.0.1"
    port: int = 8000
    workers: int = Field(2, ge=0, le=256, description="Worker processes `rltrain serve` starts.")
    api_processes: int = Field(
        1, ge=1, le=64,
        description="Processes `rltrain serve` answers requests in, on one port (each an event loop, so at most "
                    "one core's worth of requests; more use more cores).")
    shutdown_grace_seconds: int = Field(
        10, ge=0, le=300,
        description="On SIGTERM, `serve` lets requests finish for at most this long, then closes the connections "
                    "that linger; a second SIGTERM or SIGINT closes them at once (jobs are requeued either way).")

    executor: Literal["local", "ray"] = Field(
        "local", description="Where claimed jobs train: local (this machine's worker processes) or ray (an actor "
                             "per job on the Ray cluster at ray_address; needs the [ray] extra).")
    ray_address: str | None = Field(
        None, description="The Ray cluster's address (host:port of its head, or ray://...) for executor ray; "
                          "a loopback address keeps the cluster on loopback.")
    ray_stop_grace_seconds: float = Field(
        10.0, gt=0, le=600,
        description="A Ray job asked to cancel or pause that is still training this long after is killed "
                    "(ray.kill), and recorded cancelled or paused by the claimer.")
    ray_placement_seconds: float = Field(
        120.0, gt=0, le=3600,
        description="A Ray actor that no node starts within this long is killed and its job goes back to the queue.")
    poll_interval: float = Field(0.5, gt=0, description="Seconds an idle worker waits between queue polls.")
    heartbeat_interval: float = Field(0.5, gt=0, description="Seconds between a worker's heartbeats.")
    lease_seconds: float = Field(30.0, gt=0, description="A claim expires this long after the last heartbeat.")
    max_attempts: int = Field(3, ge=1, description="Claims a job gets before it fails with worker_lost.")
    metrics_flush_interval: float = Field(0.5, gt=0, description="Seconds between batched metric writes.")
    events_poll_interval: float = Field(
        1.0, gt=0,
        description="Seconds between the API's fallback checks for new events of the jobs being followed "
                    "(writers signal each commit at once: event_signal.py).",
    )
    ws_compression: bool = Field(
        False, description="Offer permessage-deflate on event WebSockets (costs the API CPU per message per socket).",
    )
    torch_threads: int = Field(1, ge=1, le=256, description="Torch intra-op threads per worker process.")
    worker_nice: int = Field(
        10, ge=0, le=19,
        description="How much lower than the API worker processes run (Unix nice): training yields the CPU to "
                    "requests, and takes what they leave.")
    warm_up: bool = Field(True, description="Workers train each agent briefly at start, so first jobs run at speed.")

    max_body_bytes: int = Field(1_000_000, ge=1024, description="Largest request body accepted.")
    max_total_timesteps: int = Field(10_000_000, ge=1)
    max_total_episodes: int = Field(1_000_000, ge=1)
    max_predict_observations: int = Field(1024, ge=1)
    predict_cache_bytes: int = Field(
        256 * 2**20, ge=0, description="Memory the API may keep parsed policies in, for /predict and /policy.")

    auth: bool = Field(True, description="Require API keys (RLTRAIN_AUTH=false or --no-auth: loopback only).")
    api_key: str | None = Field(
        None, description=f"An operator key, always valid (user 'operator'); at least {MIN_OPERATOR_KEY_LENGTH} "
                          "characters.",
    )
    max_active_jobs_per_user: int = Field(100, ge=1, description="Queued, running and paused jobs per user.")
    max_submissions_per_minute: int = Field(120, ge=1, description="POST /jobs per user per minute (then 429).")
    max_eval_episodes: int = Field(100, ge=1, description="Episodes per evaluation.")
    max_group_seeds: int = Field(100, ge=1, description="Seeds (jobs) in one group.")
    max_sweep_trials: int = Field(500, ge=1, description="Trials in one sweep.")
    sweep_interval: float = Field(1.0, gt=0, description="Seconds between the API's passes over running sweeps.")
    run_sweeps: bool = Field(
        True, description="Run the sweep scheduler in this API process (exactly one API process should).")
    max_job_memory_bytes: int = Field(
        2 * 2**30, ge=2**20,
        description="Estimated memory of a job's worker process (buffers, rollouts, checkpoint copies and the "
                    "process's baseline); larger jobs are refused at submission.")
    job_memory_headroom_bytes: int = Field(
        1 * 2**30, ge=0,
        description="Worker processes run each job under a memory limit of its estimate plus this; a job past "
                    "it fails with memory_limit and the worker carries on.")
    max_checkpoint_bytes: int = Field(
        512 * 2**20, ge=2**20,
        description="Largest checkpoint a job may write (also capped by what the database stores in one value).")
    max_network_parameters: int = Field(20_000_000, ge=1000, description="Estimated parameters per job.")

    plugins: list[str] = Field(
        default_factory=list, description="Modules imported at start-up that may register agents."
    )

    @field_validator("api_key")
    @classmethod
    def _long_enough(cls, key: str | None) -> str | None:
        if key is not None and len(key) < MIN_OPERATOR_KEY_LENGTH:
            raise ValueError(f"the operator key (RLTRAIN_API_KEY) must be at least {MIN_OPERATOR_KEY_LENGTH} "
                             f"characters, not {len(key)}; "
                             "`python -c 'import secrets; print(secrets.token_urlsafe(32))'` makes one")
        return key

    @model_validator(mode="after")
    def _lease_outlasts_heartbeats(self) -> Settings:
        if self.lease_seconds < MIN_HEARTBEATS_PER_LEASE * self.heartbeat_interval:
            raise ValueError(
                f"lease_seconds ({self.lease_seconds}) must be at least {MIN_HEARTBEATS_PER_LEASE} heartbeat "
                f"intervals ({MIN_HEARTBEATS_PER_LEASE} x {self.heartbeat_interval} s): a shorter lease expires "
                "while its worker is alive, and another worker redoes the job")
        return self

    @property
    def stale_after_seconds(self) -> float:
        """How old a running job's last heartbeat is when its worker counts as gone."""
        return STALE_HEARTBEATS * self.heartbeat_interval

    @property
    def key_file(self) -> Path:
        """Where `serve` keeps the key it created on first start (mode 0600); CLI and SDK look here."""
        return self.data_dir / KEY_FILE_NAME

    def resolved_database_url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir.expanduser() / 'rltrain.db').resolve()}"


def load_plugins(settings: Settings) -> None:
    """Import the operator's plugin modules (settings only; never a user's string)."""
    import importlib

    for module in settings.plugins:
        importlib.import_module(module)
