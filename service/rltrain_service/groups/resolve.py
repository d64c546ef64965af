"""A group request checked and resolved: one job spec per seed, or a 422 naming the field."""

from __future__ import annotations

from collections import Counter

from rltrain_service.agents.base import jobs_memory_bytes
from rltrain_service.agents.packed import unpackable_reason
from rltrain_service.errors import ValidationFailed
from rltrain_service.jobs.resolve import estimate_job, gib, resolve_job
from rltrain_service.settings import Settings
from rltrain_service.spec import GroupCreate, JobSpec


def resolve_group(request: GroupCreate, settings: Settings) -> list[JobSpec]:
    """One resolved spec per seed, or a 422 naming the field (``job.<field>``, ``seeds``, ``n_seeds``)."""
    if (request.seeds is None) == (request.n_seeds is None):
        raise ValidationFailed.at(["seeds"], "give seeds (a list) or n_seeds (a count), not both and not neither")
    if request.job.seed is not None:
        raise ValidationFailed.at(["job", "seed"], "a group's seeds go in seeds (or n_seeds), not in the job")
    field = "seeds" if request.seeds is not None else "n_seeds"
    if len(request.seeds or ()) > settings.max_group_seeds or (request.n_seeds or 0) > settings.max_group_seeds:
        raise ValidationFailed.at([field], f"at most {settings.max_group_seeds} seeds in a group")
    seeds = request.seed_list()  # bounded now
    if any(not 0 <= seed < 2**32 for seed in seeds):
        raise ValidationFailed.at(["seeds"], "each seed is between 0 and 2**32 - 1")
    if len(set(seeds)) != len(seeds):
        repeated = sorted(seed for seed, n in Counter(seeds).items() if n > 1)
        raise ValidationFailed.at(["seeds"], f"seeds must be distinct ({repeated[:5]} repeat)")
    try:
        first = resolve_job(request.job.model_copy(update={"seed": seeds[0]}), settings)
    except ValidationFailed as exc:
        raise exc.under("job") from None
    if request.pack > 1:
        if (reason := unpackable_reason(first.agent)) is not None:
            raise ValidationFailed.at(["pack"], reason)
        if first.device.startswith("cuda") or first.resources.num_gpus:
            raise ValidationFailed.at(["pack"], "packed seeds train on the CPU: ask for no GPU, or set pack to 1")
        packed = jobs_memory_bytes([estimate_job(first).memory_bytes] * min(request.pack, len(seeds)))
        if packed > settings.max_job_memory_bytes:
            raise ValidationFailed.at(["pack"], f"{request.pack} packed seeds would need about {gib(packed)} in "
                                                f"one worker, more than {gib(settings.max_job_memory_bytes)} "
                                                "(max_job_memory_bytes)")
    return [first.model_copy(update={"seed": seed}) for seed in seeds]
