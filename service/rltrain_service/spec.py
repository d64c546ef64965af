"""A job's options, in one model.

``JobOptions`` is every option a user chooses. ``JobCreate`` (the body of ``POST /jobs``) is those
options with an optional seed; ``JobSpec`` is the same options once resolved (``jobs/resolve.py``): every
default filled in, the seed chosen, hyperparameters merged over the agent's tuned per-env defaults and
validated, and the env's "solved" threshold recorded. The spec is frozen, stored as it is (the
``jobs.spec`` column), trained from directly by the worker, and embedded in ``JobPublic``.

Adding a job option is one field here (plus a migration when the queue must query it as a column).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, create_model


class StrictModel(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


class EvalConfig(StrictModel):
    every_timesteps: int | None = Field(
        5000, ge=1, le=100_000_000, description="Evaluate every this many env steps; null: only at the end."
    )
    episodes: int = Field(10, ge=1, le=1000, description="Episodes per evaluation.")


class CheckpointConfig(StrictModel):
    """When periodic (resumable) checkpoints are saved: every ``every_seconds`` of training, and/or every
    ``every_timesteps`` env steps, whichever falls due first. They bound what a crashed worker loses;
    a shutdown or pause saves one anyway."""

    every_timesteps: int | None = Field(
        None, ge=1, le=100_000_000,
        description="Save a periodic (resumable) checkpoint every this many env steps; null: not by steps.",
    )
    every_seconds: float | None = Field(
        30.0, ge=0.1, le=86_400.0,
        description="Save a periodic checkpoint every this many seconds of training; null: not by time.",
    )
    keep_last: int = Field(3, ge=1, le=100, description="Periodic checkpoints kept (best and final always are).")


class Resources(StrictModel):
    """What the executor must give the job: Ray reserves these on the node it places the job on; a local
    worker runs a job only if its machine has them. A request no live executor could ever satisfy is a
    422 (``jobs/capacity.py``)."""

    num_cpus: float = Field(1.0, gt=0, le=1024, description="CPU cores (fractions allowed).")
    num_gpus: float = Field(0.0, ge=0, le=64, description="GPUs (fractions allowed: 0.25 shares one GPU).")
    memory: int | None = Field(
        None, ge=2**20, le=2**50,
        description="Bytes of memory; null: the job's own estimate (buffers, rollouts, the worker's baseline).")


#: ``auto``: a GPU when the job's resources ask for one and the node has one, else the CPU.
DEVICE_PATTERN = r"^(auto|cpu|cuda|cuda:[0-9]{1,2})$"


class JobOptions(StrictModel):
    """Every option of a training job. ``hyperparameters`` and ``env_kwargs`` are validated per agent and env."""

    agent: str = Field(..., max_length=64, description="The agent; see GET /agents.")
    env: str = Field(..., max_length=64, description="An environment id; see GET /envs.")
    env_kwargs: dict[str, Any] = Field(default_factory=dict, description="Validated per env; see GET /envs.")
    hyperparameters: dict[str, Any] = Field(
        default_factory=dict, description="Validated per agent; unknown keys are rejected; defaults filled in."
    )
    total_timesteps: int | None = Field(None, ge=1, description="Stop after this many env steps.")
    total_episodes: int | None = Field(None, ge=1, description="Stop after this many episodes.")
    eval: EvalConfig = Field(default_factory=EvalConfig)
    stop_on_eval_return: float | None = Field(
        None, ge=-1e9, le=1e9, description="Finish early, solved, once an evaluation's mean reaches this."
    )
    checkpoint: CheckpointConfig = Field(default_factory=CheckpointConfig)
    name: str | None = Field(None, max_length=200)
    tags: list[str] = Field(default_factory=list, max_length=20)
    priority: int = Field(0, ge=-1000, le=1000, description="Higher runs first; ties in submission order.")
    time_limit_seconds: float | None = Field(
        None, gt=0, le=30 * 86400, description="Fail the job (code timeout) after this much training time."
    )
    resources: Resources = Field(default_factory=Resources, description="What the executor must give the job.")
    device: str = Field("auto", pattern=DEVICE_PATTERN,
                        description="auto (a GPU when resources.num_gpus > 0 and the worker has CUDA, else the CPU) "
                                    "| cpu | cuda | cuda:N (these need resources.num_gpus).")


class JobCreate(JobOptions):
    """A training job to run (the body of ``POST /jobs``)."""

    seed: int | None = Field(None, ge=0, le=2**32 - 1, description="When absent the server picks one.")


class JobSpec(JobOptions):
    """A job's options resolved: what is stored, what the worker trains from, what ``JobPublic`` shows."""

    model_config = ConfigDict(frozen=True)

    seed: int = Field(..., ge=0, le=2**32 - 1)
    solved_return: float | None = Field(
        None, description="The env's 'solved' threshold (CartPole-v1: 475), used when stop_on_eval_return is null."
    )


class GroupCreate(StrictModel):
    """One job spec trained once per seed (the body of ``POST /groups``): give ``seeds``, or ``n_seeds``
    for seeds 0 to n-1. The spec's own ``seed`` stays unset."""

    job: JobCreate
    seeds: list[int] | None = Field(None, min_length=1, description="The seeds, one job each; distinct.")
    n_seeds: int | None = Field(None, ge=1, description="Instead of seeds: seeds 0, 1, ..., n_seeds - 1.")
    pack: int = Field(1, ge=1, le=64, description=(
        "Train up to this many of the seeds together in one worker process, as one batched model (PPO "
        "only; each seed stays its own job); 1: each seed in its own process."))

    def seed_list(self) -> list[int]:
        if self.seeds is not None:
            return list(self.seeds)
        return list(range(self.n_seeds or 0))


#: What ``POST /jobs/{id}/clone`` may change: every JobCreate field but the agent and the env (the clone of
#: a job on another env would carry hyperparameters tuned for the first). Built from JobCreate, so a new
#: job option is a clone override too.
CLONE_KEEPS = frozenset({"agent", "env"})


def _overrides_model() -> type[StrictModel]:
    fields: dict[str, Any] = {}
    for name, field in JobCreate.model_fields.items():
        if name not in CLONE_KEEPS:
            annotation: Any = field.annotation
            fields[name] = (annotation | None, None)
    model: type[StrictModel] = create_model("JobOverrides", __base__=StrictModel, **fields)
    model.__doc__ = ("Overrides for a clone: any JobCreate field but agent and env. hyperparameters, env_kwargs, "
                     "eval and checkpoint are merged key by key over the original's; the rest replace it. "
                     "Without a seed the clone keeps the original's.")
    return model


if TYPE_CHECKING:
    JobOverrides = StrictModel
else:
    JobOverrides = _overrides_model()


class FloatRange(StrictModel):
    type: Literal["float"]
    low: float
    high: float
    log: bool = Field(False, description="Sample on a log scale (low must be above zero).")
    num: int | None = Field(None, ge=2, le=100, description="grid only: this many values from low to high.")


class IntRange(StrictModel):
    type: Literal["int"]
    low: int
    high: int
    log: bool = Field(False, description="Sample on a log scale (low must be above zero).")
    num: int | None = Field(None, ge=2, le=100, description="grid only: this many values (default every integer).")


class Choice(StrictModel):
    type: Literal["choice"]
    choices: list[Any] = Field(..., min_length=1, max_length=100)


Dimension = Annotated[FloatRange | IntRange | Choice, Field(discriminator="type")]


class Objective(StrictModel):
    """What a trial is ranked by: ``metric`` of the evaluations, per seed at its ``last`` or ``best``
    evaluation, aggregated over the trial's seeds."""

    metric: str = Field("eval_return_mean", max_length=64)
    mode: Literal["max", "min"] = "max"
    aggregate: Literal["iqm", "mean", "median"] = "iqm"
    at: Literal["last", "best"] = "last"


class PrunerConfig(StrictModel):
    """``median``: stop a trial whose aggregate at an evaluation is worse than the median of the finished
    trials' at the same evaluation (Optuna's MedianPruner), after ``n_startup_trials`` finished trials and
    from evaluation ``n_warmup_evaluations`` on."""

    type: Literal["median", "none"] = "none"
    n_startup_trials: int = Field(5, ge=0, le=1000)
    n_warmup_evaluations: int = Field(1, ge=0, le=10_000)


class SweepCreate(StrictModel):
    """A hyperparameter search (the body of ``POST /sweeps``): each trial is a group of ``seeds``."""

    job: JobCreate
    space: dict[str, Dimension] = Field(..., min_length=1, max_length=20,
                                        description="Hyperparameter name -> its range or choices.")
    method: Literal["grid", "random", "tpe"] = "tpe"
    n_trials: int = Field(..., ge=1, description="Trials to run (a grid: at least its size).")
    seeds: list[int] | None = Field(None, min_length=1, description="Seeds of every trial; distinct.")
    n_seeds: int | None = Field(None, ge=1, description="Instead of seeds: seeds 0 to n_seeds - 1.")
    max_concurrent: int = Field(2, ge=1, le=256, description="Trials running at once.")
    pack: int = Field(1, ge=1, le=64, description=(
        "Train up to this many of a trial's seeds together in one worker process (a group's pack; PPO)."))
    objective: Objective = Field(default_factory=Objective)
    pruner: PrunerConfig = Field(default_factory=PrunerConfig)
    sampler_seed: int = Field(0, ge=0, le=2**32 - 1, description="Seeds the random and TPE samplers.")
    name: str | None = Field(None, max_length=200)

    def group_request(self) -> GroupCreate:
        return GroupCreate(job=self.job, seeds=self.seeds, n_seeds=self.n_seeds)
