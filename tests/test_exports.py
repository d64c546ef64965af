"""Exports: CSV and JSON lines parsed back equal to /metrics, a group's curves CSV equal to its curves,
TensorBoard files read back by TensorBoard's own reader."""

from __future__ import annotations

import csv
import io
import json
import tarfile

import pytest

from .factories import gridworld_spec

JOB = gridworld_spec(total_episodes=120, eval={"every_timesteps": 300, "episodes": 3})


@pytest.fixture
def trained(api, run_queue) -> str:
    job_id = api.post("/api/v1/jobs", json=JOB).json()["id"]
    assert run_queue() == 1
    return job_id


def all_metrics(api, job_id: str, **params) -> list[dict]:
    return api.get(f"/api/v1/jobs/{job_id}/metrics", params={"limit": 5000, **params}).json()["data"]


def without_flag(metrics: list[dict]) -> list[dict]:
    """What the CSV holds of each metric (its superseded column only comes with include_superseded)."""
    return [{k: v for k, v in m.items() if k != "superseded"} for m in metrics]


def parsed_csv(text: str) -> list[dict]:
    """The CSV export read back into Metric dictionaries (values: the non-empty value cells)."""
    rows = list(csv.DictReader(io.StringIO(text)))
    out = []
    for row in rows:
        fixed = {"seq": int(row.pop("seq")), "kind": row.pop("kind"), "timestep": int(row.pop("timestep")),
                 "episode": int(row.pop("episode")), "time": row.pop("time")}
        fixed["values"] = {name: float(cell) for name, cell in row.items() if cell != ""}
        out.append(fixed)
    return out


def test_the_csv_and_jsonl_exports_read_back_equal_to_metrics(api, trained):
    expected = all_metrics(api, trained)
    assert {m["kind"] for m in expected} >= {"episode", "eval"}

    response = api.get(f"/api/v1/jobs/{trained}/metrics.csv")
    assert response.status_code == 200 and response.headers["content-type"].startswith("text/csv")
    assert f'filename="{trained}-metrics.csv"' in response.headers["content-disposition"]
    header = response.text.splitlines()[0].split(",")
    assert header[:5] == ["seq", "kind", "timestep", "episode", "time"] and header[5:] == sorted(header[5:])
    assert parsed_csv(response.text) == without_flag(expected)

    lines = api.get(f"/api/v1/jobs/{trained}/metrics.jsonl").text.splitlines()
    assert [json.loads(line) for line in lines] == expected

    evals = all_metrics(api, trained, kind="eval")
    assert parsed_csv(api.get(f"/api/v1/jobs/{trained}/metrics.csv", params={"kind": "eval"}).text) == \
        without_flag(evals)
    jsonl = api.get(f"/api/v1/jobs/{trained}/metrics.jsonl", params={"kind": "eval"}).text.splitlines()
    assert [json.loads(line) for line in jsonl] == evals


def test_exports_span_many_pages(api, trained, monkeypatch):
    from rltrain_service.exports import tables

    monkeypatch.setattr(tables, "PAGE", 7)  # every page boundary of a short run
    expected = all_metrics(api, trained)
    assert len(expected) > 3 * 7
    assert parsed_csv(api.get(f"/api/v1/jobs/{trained}/metrics.csv").text) == without_flag(expected)
    assert [json.loads(x) for x in api.get(f"/api/v1/jobs/{trained}/metrics.jsonl").text.splitlines()] == expected


def test_exports_of_an_unknown_or_anothers_job_or_group_are_404(api):
    for path in ("/jobs/job_nope/metrics.csv", "/jobs/job_nope/metrics.jsonl", "/jobs/job_nope/tensorboard",
                 "/groups/grp_nope/curves.csv", "/groups/grp_nope/tensorboard"):
        response = api.get(f"/api/v1{path}")
        assert response.status_code == 404 and response.json()["error"]["code"] == "not_found", path


def test_a_groups_curves_csv_holds_its_curves(api, run_queue):
    group = api.post("/api/v1/groups", json={"job": {k: v for k, v in JOB.items() if k != "seed"},
                                              "n_seeds": 3}).json()
    run_queue()
    params = {"points": 25, "kind": "episode", "metric": ["return", "length"]}
    curves = api.get(f"/api/v1/groups/{group['id']}", params=params).json()["curves"]
    rows = list(csv.DictReader(io.StringIO(api.get(f"/api/v1/groups/{group['id']}/curves.csv", params=params).text)))
    for name in ("return", "length"):
        mine = [r for r in rows if r["metric"] == name]
        assert [float(r["timestep"]) for r in mine] == curves[name]["timestep"]
        assert [int(r["n_seeds"]) for r in mine] == curves[name]["n_seeds"]
        for column in ("mean", "std", "median", "iqm", "iqm_ci_low", "iqm_ci_high"):
            assert [float(r[column]) if r[column] else None for r in mine] == curves[name][column]


def read_runs(archive: bytes, tmp_path) -> dict[str, dict[str, list[tuple[int, float]]]]:
    """Each run's scalars (tag -> [(step, value)]) as TensorBoard's EventAccumulator reads them."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    with tarfile.open(fileobj=io.BytesIO(archive), mode="r:gz") as tar:
        tar.extractall(tmp_path, filter="data")
    runs = {}
    for events_file in tmp_path.rglob("events.out.tfevents*"):
        accumulator = EventAccumulator(str(events_file.parent), size_guidance={"scalars": 0})
        accumulator.Reload()
        runs[events_file.parent.relative_to(tmp_path).as_posix()] = {
            tag: [(s.step, s.value) for s in accumulator.Scalars(tag)] for tag in accumulator.Tags()["scalars"]}
    return runs


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_tensorboard_files_read_back_by_tensorboards_reader(api, trained, tmp_path):
    response = api.get(f"/api/v1/jobs/{trained}/tensorboard")
    assert response.status_code == 200 and response.headers["content-type"] == "application/gzip"
    runs = read_runs(response.content, tmp_path)
    assert list(runs) == [trained]
    scalars = runs[trained]
    for kind in ("episode", "eval"):
        metrics = all_metrics(api, trained, kind=kind)
        for name in metrics[0]["values"]:
            assert scalars[f"{kind}/{name}"] == [(m["timestep"], pytest.approx(m["values"][name], rel=1e-6))
                                                 for m in metrics], name


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_a_groups_tensorboard_export_has_one_run_per_seed(api, run_queue, tmp_path):
    group = api.post("/api/v1/groups", json={"job": {k: v for k, v in JOB.items() if k != "seed"},
                                              "seeds": [7, 8]}).json()
    run_queue()
    runs = read_runs(api.get(f"/api/v1/groups/{group['id']}/tensorboard").content, tmp_path)
    assert set(runs) == {f"{group['id']}/seed_7", f"{group['id']}/seed_8"}
    for seed, job_id in zip((7, 8), group["job_ids"], strict=True):
        evals = all_metrics(api, job_id, kind="eval")
        assert [step for step, _ in runs[f"{group['id']}/seed_{seed}"]["eval/eval_return_mean"]] == \
            [m["timestep"] for m in evals]
