"""How a sweep looks from outside: its trials ranked by objective, the best so far, counts by state."""

from __future__ import annotations

from collections import Counter
from typing import Any

from rltrain_service.db.models import Sweep, SweepTrial

TRIAL_STATES = ("running", "complete", "pruned", "failed")


def trial_public(trial: SweepTrial) -> dict[str, Any]:
    evaluations = sorted(trial.intermediate.items(), key=lambda kv: int(kv[0]))
    return {"number": trial.number, "hyperparameters": trial.params, "group_id": trial.group_id,
            "state": trial.state, "objective": trial.objective, "error": trial.error,
            "last_intermediate": evaluations[-1][1] if evaluations else None, "evaluations": len(evaluations),
            "created_at": trial.created_at, "finished_at": trial.finished_at}


def ranked(sweep: Sweep, trials: list[SweepTrial]) -> list[SweepTrial]:
    """Finished trials best first by objective, then the running, pruned and failed ones by number."""
    maximise = sweep.request["objective"]["mode"] == "max"
    complete = sorted((t for t in trials if t.state == "complete" and t.objective is not None),
                      key=lambda t: (-t.objective if maximise else t.objective, t.number))  # type: ignore[operator]
    rest = sorted((t for t in trials if t not in complete), key=lambda t: (TRIAL_STATES.index(t.state), t.number))
    return complete + rest


def sweep_public(sweep: Sweep, trials: list[SweepTrial]) -> dict[str, Any]:
    order = ranked(sweep, trials)
    best = order[0] if order and order[0].state == "complete" else None
    counts = Counter(t.state for t in trials)
    return {"id": sweep.id, "name": sweep.name, "status": sweep.status, "created_at": sweep.created_at,
            "finished_at": sweep.finished_at, "request": sweep.request,
            "trial_counts": {state: counts.get(state, 0) for state in TRIAL_STATES},
            "trials": [trial_public(t) for t in order], "best": trial_public(best) if best else None}
