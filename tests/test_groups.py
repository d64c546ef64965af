"""Groups: one spec, N seeds; their aggregates checked against numbers computed by hand from each seed's
stored metrics, the IQM and its bootstrap interval against rliable, bad input, and acting on all seeds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rltrain_service.groups import aggregate
from rltrain_service.groups.aggregate import Series

GROUP_JOB = {"agent": "q_learning", "env": "GridWorld-v0", "total_episodes": 150,
             "eval": {"every_timesteps": 300, "episodes": 5}}
SEEDS = [3, 1, 4, 5, 9]


def by_hand_iqm(values: list[float]) -> float:
    """The mean of the middle 50 %: drop floor(n / 4) values from each end of the sorted values."""
    ordered = sorted(values)
    cut = int(0.25 * len(ordered))
    middle = ordered[cut:len(ordered) - cut]
    return sum(middle) / len(middle)


def test_a_five_seed_group_aggregates_each_seeds_stored_metrics(api, run_queue):
    created = api.post("/api/v1/groups", json={"job": GROUP_JOB, "seeds": SEEDS})
    assert created.status_code == 201, created.text
    group = created.json()
    assert created.headers["location"] == f"/api/v1/groups/{group['id']}"
    assert group["seeds"] == SEEDS and len(group["job_ids"]) == 5 and group["status"]["queued"] == 5
    jobs = [api.get(f"/api/v1/jobs/{job_id}").json() for job_id in group["job_ids"]]
    assert [j["seed"] for j in jobs] == SEEDS and {j["group_id"] for j in jobs} == {group["id"]}
    assert run_queue() == 5

    points = 40
    read = api.get(f"/api/v1/groups/{group['id']}", params={"points": points, "min_seed_fraction": 0.6})
    assert read.status_code == 200, read.text
    body = read.json()
    assert body["state"] == "finished" and body["status"]["succeeded"] == 5

    # Each seed's eval curve as /metrics gives it, put on the grid by hand.
    series = []
    for job_id in group["job_ids"]:
        evals = api.get(f"/api/v1/jobs/{job_id}/metrics", params={"kind": "eval"}).json()["data"]
        series.append(([m["timestep"] for m in evals], [m["values"]["eval_return_mean"] for m in evals]))
    assert len({s[0][-1] for s in series}) > 1, "the seeds should end at different timesteps (episode budget)"
    start, end = min(s[0][0] for s in series), max(s[0][-1] for s in series)
    grid = [start + (end - start) * i / (points - 1) for i in range(points)]
    needed = math.ceil(0.6 * 5)
    rows = []
    for t in grid:
        values = [float(np.interp(t, steps, vals)) for steps, vals in series if steps[0] <= t <= steps[-1]]
        rows.append((t, values))
    kept = [i for i, (_, values) in enumerate(rows) if len(values) >= needed]
    rows = rows[kept[0]:kept[-1] + 1]

    curve = body["curves"]["eval_return_mean"]
    assert curve["kind"] == "eval" and curve["seeds_with_data"] == 5 and curve["min_seeds"] == needed
    assert curve["timestep"] == pytest.approx([t for t, _ in rows])
    assert curve["n_seeds"] == [len(values) for _, values in rows]
    assert curve["mean"] == pytest.approx([sum(v) / len(v) for _, v in rows])
    assert curve["median"] == pytest.approx([float(np.median(v)) for _, v in rows])
    assert curve["std"] == pytest.approx([float(np.std(v)) for _, v in rows], abs=1e-9)
    assert curve["iqm"] == pytest.approx([by_hand_iqm(v) for _, v in rows])
    assert all(lo <= m + 1e-9 and m <= hi + 1e-9
               for lo, m, hi in zip(curve["iqm_ci_low"], curve["iqm"], curve["iqm_ci_high"], strict=True))
    assert kept[-1] < points - 1  # only the longest seed reaches the last grid point
    assert curve["cut_at"] == pytest.approx(grid[kept[-1]]) and "fewer than 3 of the 5 seeds" in curve["note"]

    final = body["final"]
    finals = [vals[-1] for _, vals in series]
    assert [r["seed"] for r in final["seeds"]] == SEEDS
    assert [r["final_eval_return"] for r in final["seeds"]] == pytest.approx(finals)
    assert [r["best_eval_return"] for r in final["seeds"]] == pytest.approx([max(v) for _, v in series])
    assert final["final_eval_return"]["mean"] == pytest.approx(sum(finals) / 5)
    assert final["final_eval_return"]["iqm"] == pytest.approx(by_hand_iqm(finals))
    assert final["final_eval_return"]["median"] == pytest.approx(float(np.median(finals)))
    assert final["solved_threshold"] is None and final["fraction_solved"] == 0.0  # GridWorld has no threshold

    episodes = api.get(f"/api/v1/groups/{group['id']}", params={"kind": "episode", "metric": ["return", "length"]})
    assert set(episodes.json()["curves"]) == {"return", "length"}
    assert episodes.json()["curves"]["return"]["kind"] == "episode"
    missing = api.get(f"/api/v1/groups/{group['id']}", params={"metric": "no_such_metric"}).json()
    assert missing["curves"] == {"no_such_metric": None}


def test_steps_to_solve_and_the_fraction_solved_come_from_the_threshold(api, run_queue):
    job = {**GROUP_JOB, "stop_on_eval_return": 9.0, "total_episodes": 400}
    group = api.post("/api/v1/groups", json={"job": job, "n_seeds": 3}).json()
    assert group["seeds"] == [0, 1, 2]
    run_queue()
    final = api.get(f"/api/v1/groups/{group['id']}").json()["final"]
    assert final["solved_threshold"] == 9.0
    for row in final["seeds"]:
        evals = api.get(f"/api/v1/jobs/{row['job_id']}/metrics", params={"kind": "eval"}).json()["data"]
        reached = [m["timestep"] for m in evals if m["values"]["eval_return_mean"] >= 9.0]
        assert row["solved"] == bool(reached) and row["steps_to_solve"] == (reached[0] if reached else None)
    solved = [r["steps_to_solve"] for r in final["seeds"] if r["solved"]]
    assert final["fraction_solved"] == pytest.approx(len(solved) / 3)
    assert solved, "a GridWorld Q-learner solves the 4x4 grid within 400 episodes"
    assert final["steps_to_solve"]["median"] == pytest.approx(float(np.median(solved)))


@pytest.mark.filterwarnings("ignore::DeprecationWarning", "ignore::FutureWarning", "ignore::UserWarning")
@pytest.mark.parametrize("n", [3, 5, 10, 16])
def test_iqm_and_its_bootstrap_interval_match_rliable(n):
    rliable_library = pytest.importorskip("rliable.library")  # the test extra installs it; CI has it
    from rliable import metrics

    scores = np.random.default_rng(n).normal(loc=200, scale=80, size=n)
    point, intervals = rliable_library.get_interval_estimates(
        {"group": scores.reshape(-1, 1)}, lambda s: np.array([metrics.aggregate_iqm(s)]), reps=20_000)
    assert aggregate.iqm(scores) == pytest.approx(point["group"][0])
    low, high = aggregate.iqm_interval(scores, reps=20_000)
    assert low == pytest.approx(intervals["group"][0][0], abs=0.03 * scores.std())
    assert high == pytest.approx(intervals["group"][1][0], abs=0.03 * scores.std())


def test_a_curve_ends_where_too_few_seeds_remain_and_says_so():
    long = Series.of([(0, 0.0), (1000, 10.0)])
    short = Series.of([(0, 2.0), (500, 4.0)])
    curve = aggregate.curve([long, long, short], points=11, min_seed_fraction=1.0)
    assert curve is not None
    assert curve.timestep == pytest.approx([0, 100, 200, 300, 400, 500])
    assert curve.n_seeds == [3] * 6 and curve.cut_at == 500
    assert "fewer than 3 of the 3 seeds" in (curve.note or "")
    assert curve.mean[-1] == pytest.approx((5.0 + 5.0 + 4.0) / 3)
    whole = aggregate.curve([long, long, short], points=11, min_seed_fraction=0.5)
    assert whole is not None and whole.cut_at is None and whole.timestep[-1] == 1000 and whole.n_seeds[-1] == 2
    assert aggregate.curve([], points=11, min_seed_fraction=0.5) is None


def test_group_input_errors_name_the_field_and_create_nothing(api, settings):
    bad = [
        ({"job": GROUP_JOB}, "seeds"),
        ({"job": GROUP_JOB, "seeds": [1], "n_seeds": 2}, "seeds"),
        ({"job": {**GROUP_JOB, "seed": 3}, "seeds": [1, 2]}, "job.seed"),
        ({"job": GROUP_JOB, "seeds": [1, 2, 1]}, "seeds"),
        ({"job": GROUP_JOB, "seeds": []}, "seeds"),
        ({"job": GROUP_JOB, "seeds": [-1]}, "seeds"),
        ({"job": GROUP_JOB, "n_seeds": settings.max_group_seeds + 1}, "n_seeds"),
        ({"job": {**GROUP_JOB, "hyperparameters": {"nope": 1}}, "n_seeds": 2}, "job.hyperparameters.nope"),
        ({"job": {**GROUP_JOB, "agent": "nope"}, "n_seeds": 2}, "job.agent"),
        ({"job": GROUP_JOB, "n_seeds": 2, "extra": 1}, "extra"),
    ]
    for body, field in bad:
        response = api.post("/api/v1/groups", json=body)
        assert response.status_code == 422, (body, response.text)
        assert response.json()["error"]["message"].startswith(field), (field, response.json())
    assert api.get("/api/v1/groups").json()["data"] == []
    assert api.get("/api/v1/jobs").json()["data"] == []


def test_a_group_counts_as_n_jobs_against_the_active_limit(api, settings):
    settings.max_active_jobs_per_user = 4
    api.post("/api/v1/jobs", json={**GROUP_JOB, "seed": 0}).raise_for_status()
    refused = api.post("/api/v1/groups", json={"job": GROUP_JOB, "n_seeds": 4})
    assert refused.status_code == 429 and "4 jobs more would pass the limit of 4" in refused.json()["error"]["message"]
    assert len(api.get("/api/v1/jobs").json()["data"]) == 1 and api.get("/api/v1/groups").json()["data"] == []
    assert api.post("/api/v1/groups", json={"job": GROUP_JOB, "n_seeds": 3}).status_code == 201


def test_another_users_group_is_404_and_listings_are_per_user(api, app, db):
    from fastapi.testclient import TestClient

    from rltrain_service.auth import create_key

    group = api.post("/api/v1/groups", json={"job": GROUP_JOB, "n_seeds": 2}).json()
    bob = {"Authorization": f"Bearer {create_key(db, 'bob')[1]}"}
    with TestClient(app, headers=bob) as other:
        for method, path in [("GET", ""), ("POST", "/cancel"), ("POST", "/pause"), ("POST", "/resume")]:
            response = other.request(method, f"/api/v1/groups/{group['id']}{path}")
            assert response.status_code == 404, (path, response.text)
        assert other.get("/api/v1/groups").json()["data"] == []
    assert [g["id"] for g in api.get("/api/v1/groups").json()["data"]] == [group["id"]]


def test_pause_resume_and_cancel_act_on_every_seed(api):
    group = api.post("/api/v1/groups", json={"job": GROUP_JOB, "n_seeds": 3}).json()
    gid = group["id"]
    paused = api.post(f"/api/v1/groups/{gid}/pause")
    assert paused.status_code == 202 and paused.json()["status"]["paused"] == 3 and paused.json()["state"] == "paused"
    assert api.post(f"/api/v1/groups/{gid}/pause").status_code == 409  # nothing left to pause
    resumed = api.post(f"/api/v1/groups/{gid}/resume").json()
    assert resumed["status"]["queued"] == 3 and resumed["state"] == "queued"
    api.post(f"/api/v1/jobs/{group['job_ids'][0]}/cancel").raise_for_status()
    cancelled = api.post(f"/api/v1/groups/{gid}/cancel").json()
    assert cancelled["status"]["cancelled"] == 3 and cancelled["state"] == "finished"
    conflict = api.post(f"/api/v1/groups/{gid}/cancel")
    assert conflict.status_code == 409 and "can be cancelled" in conflict.json()["error"]["message"]


def test_a_retried_group_submission_with_its_idempotency_key_creates_nothing_more(api):
    body = {"job": GROUP_JOB, "n_seeds": 2}
    first = api.post("/api/v1/groups", json=body, headers={"Idempotency-Key": "g-1"})
    again = api.post("/api/v1/groups", json=body, headers={"Idempotency-Key": "g-1"})
    assert first.status_code == again.status_code == 201 and again.headers["idempotent-replayed"] == "true"
    assert again.json()["id"] == first.json()["id"] and again.json()["job_ids"] == first.json()["job_ids"]
    other = api.post("/api/v1/groups", json={**body, "n_seeds": 3}, headers={"Idempotency-Key": "g-1"})
    assert other.status_code == 409
    assert len(api.get("/api/v1/jobs").json()["data"]) == 2


def test_groups_list_newest_first_a_page_at_a_time(api):
    ids = [api.post("/api/v1/groups", json={"job": GROUP_JOB, "seeds": [i]}).json()["id"] for i in range(3)]
    first = api.get("/api/v1/groups", params={"limit": 2}).json()
    assert [g["id"] for g in first["data"]] == ids[::-1][:2] and first["next_cursor"]
    rest = api.get("/api/v1/groups", params={"limit": 2, "cursor": first["next_cursor"]}).json()
    assert [g["id"] for g in rest["data"]] == ids[:1] and rest["next_cursor"] is None
    assert api.get("/api/v1/groups", params={"cursor": "nope"}).status_code == 422
