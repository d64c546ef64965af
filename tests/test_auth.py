"""Auth: every HTTP route and the WebSocket need a valid key; one user never sees another's job."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from rltrain_service.auth import create_key, revoke_key
from tests.factories import gridworld_spec

API = "/api/v1"


@pytest.fixture
def alice_job(api, run_queue):
    job_id = api.post(f"{API}/jobs", json=gridworld_spec(total_episodes=100)).json()["id"]
    run_queue()
    assert api.get(f"{API}/jobs/{job_id}").json()["status"] == "succeeded"
    return job_id


def job_routes(job_id):
    return [
        ("get", f"/jobs/{job_id}", None),
        ("get", f"/jobs/{job_id}/metrics", None),
        ("get", f"/jobs/{job_id}/checkpoints", None),
        ("get", f"/jobs/{job_id}/checkpoints/best/download", None),
        ("get", f"/jobs/{job_id}/checkpoints/latest/download", None),
        ("get", f"/jobs/{job_id}/policy", None),
        ("post", f"/jobs/{job_id}/predict", {"observations": [0]}),
        ("post", f"/jobs/{job_id}/cancel", None),
        ("post", f"/jobs/{job_id}/pause", None),
        ("post", f"/jobs/{job_id}/resume", None),
    ]


def call(client, method, path, body, headers=None):
    kwargs = {"headers": headers or {}}
    if body is not None:
        kwargs["json"] = body
    return getattr(client, method)(f"{API}{path}", **kwargs)


def every_route(job_id):
    return [*job_routes(job_id), ("get", "/jobs", None), ("post", "/jobs", gridworld_spec()), ("get", "/agents", None),
            ("get", "/envs", None)]


def test_another_users_job_is_404_on_every_route_and_the_websocket(app, api, db, alice_job):
    _, bob_key = create_key(db, "bob")
    with TestClient(app, headers={"Authorization": f"Bearer {bob_key}"}) as bob:
        for method, path, body in job_routes(alice_job):
            response = call(bob, method, path, body)
            assert response.status_code == 404, (method, path, response.text)
            assert alice_job in response.json()["error"]["message"]
            assert "q_values" not in response.text and "data" not in response.json()
        assert bob.get(f"{API}/jobs").json()["data"] == []
        with bob.websocket_connect(f"{API}/jobs/{alice_job}/events") as ws, \
                pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()
        assert closed.value.code == 4404
    # and alice still sees it
    assert api.get(f"{API}/jobs/{alice_job}").status_code == 200
    assert [j["id"] for j in api.get(f"{API}/jobs").json()["data"]] == [alice_job]


@pytest.mark.parametrize("headers", [{}, {"Authorization": "Bearer rlt_wrong"}, {"Authorization": "Basic abc"}],
                         ids=["missing", "wrong", "not-bearer"])
def test_missing_or_wrong_key_is_401_everywhere_and_the_socket_closes_first(app, api, alice_job, headers):
    with TestClient(app) as anonymous:
        for method, path, body in every_route(alice_job):
            response = call(anonymous, method, path, body, headers)
            assert response.status_code == 401, (method, path)
            assert response.json()["error"]["code"] == "unauthorized"
            assert response.headers["www-authenticate"] == "Bearer"
        with anonymous.websocket_connect(f"{API}/jobs/{alice_job}/events", headers=headers) as ws, \
                pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()  # nothing but the close arrives
        assert closed.value.code == 4401
        assert anonymous.get("/healthz").status_code == 200  # health stays open


def test_a_revoked_key_stops_working(app, db):
    row, secret = create_key(db, "carol")
    with TestClient(app, headers={"Authorization": f"Bearer {secret}"}) as carol:
        assert carol.get(f"{API}/jobs").status_code == 200
        revoke_key(db, row.id)
        assert carol.get(f"{API}/jobs").status_code == 401


def test_operator_key_is_always_valid(tmp_path, database_url):
    from rltrain_service.api.app import create_app
    from rltrain_service.settings import Settings

    app = create_app(Settings(data_dir=tmp_path, database_url=database_url,
                              api_key="rlt_operator-key-of-at-least-32-characters"))
    with TestClient(app, headers={"Authorization": "Bearer rlt_operator-key-of-at-least-32-characters"}) as operator:
        job = operator.post(f"{API}/jobs", json=gridworld_spec()).json()
        assert operator.get(f"{API}/jobs/{job['id']}").status_code == 200


def test_browser_websocket_passes_the_key_as_a_subprotocol(app, api, api_key, alice_job):
    with TestClient(app) as browser:
        with browser.websocket_connect(f"{API}/jobs/{alice_job}/events",
                                       subprotocols=["rltrain.bearer", api_key]) as ws:
            assert ws.accepted_subprotocol == "rltrain.bearer"
            assert ws.receive_json()["seq"] == 1


def test_auth_off_everyone_is_local(tmp_path, database_url):
    from rltrain_service.api.app import create_app
    from rltrain_service.settings import Settings

    with TestClient(create_app(Settings(data_dir=tmp_path, database_url=database_url, auth=False))) as client:
        assert client.post(f"{API}/jobs", json=gridworld_spec()).status_code == 201
        assert len(client.get(f"{API}/jobs").json()["data"]) == 1


def test_first_start_creates_one_key_readable_by_the_owner_only(tmp_path, database_url):
    import stat

    from rltrain_service.auth import authenticate, ensure_first_key
    from rltrain_service.db.engine import Database
    from rltrain_service.settings import Settings

    settings = Settings(data_dir=tmp_path / "data", database_url=database_url)
    db = Database(database_url)
    secret = ensure_first_key(db, settings)
    assert secret and settings.key_file.read_text().strip() == secret
    assert stat.S_IMODE(settings.key_file.stat().st_mode) == 0o600
    assert ensure_first_key(db, settings) is None  # once only
    assert authenticate(db, settings, secret).user == "default"
    db.dispose()


def _keys_cli(data_dir, cwd=None):
    import os
    import subprocess
    import sys

    env = {**os.environ, "RLTRAIN_DATA_DIR": str(data_dir)}
    env.pop("RLTRAIN_DATABASE_URL", None)

    def rltrain(*args):
        return subprocess.run([sys.executable, "-m", "rltrain.cli", "keys", *args], env=env, capture_output=True,
                              text=True, timeout=60, cwd=cwd)

    return rltrain


def test_keys_never_create_a_database_and_say_which_one_they_looked_for(tmp_path):
    data_dir = tmp_path / "data"
    rltrain = _keys_cli(data_dir, cwd=tmp_path)
    for args in (("create", "--user", "erin"), ("list",)):
        done = rltrain(*args)
        assert done.returncode != 0
        assert str(data_dir / "rltrain.db") in done.stderr and "rltrain serve" in done.stderr, done.stderr
    assert not data_dir.exists() and not (tmp_path / "rltrain-data").exists()  # nothing created anywhere


def test_keys_cli_creates_lists_and_revokes(tmp_path):
    from rltrain_service.db.engine import Database
    from rltrain_service.db.migrate import upgrade_to_head
    from rltrain_service.settings import Settings

    upgrade_to_head(Settings(data_dir=tmp_path).resolved_database_url())  # as `rltrain serve` does
    rltrain = _keys_cli(tmp_path)

    created = rltrain("create", "--user", "erin", "--name", "laptop")
    assert created.returncode == 0, created.stderr
    assert f"database: sqlite:///{tmp_path / 'rltrain.db'}" in created.stderr
    key_id, secret = created.stdout.split()[0], created.stdout.strip().splitlines()[-1]
    assert secret.startswith("rlt_")
    listed = rltrain("list")
    assert key_id in listed.stdout and "erin" in listed.stdout and secret not in listed.stdout
    assert "never used" in listed.stdout
    settings = Settings(data_dir=tmp_path)
    db = Database(settings.resolved_database_url())
    from rltrain_service.auth import authenticate

    assert authenticate(db, settings, secret).user == "erin"
    assert "last used" in rltrain("list").stdout
    assert rltrain("revoke", key_id).returncode == 0
    assert "revoked" in rltrain("list").stdout
    from rltrain_service.errors import Unauthorized

    with pytest.raises(Unauthorized):
        authenticate(db, settings, secret)
    missing = rltrain("revoke", "key_nope")
    assert missing.returncode != 0 and "no API key" in missing.stderr
    db.dispose()


def test_a_keys_last_use_is_recorded_at_most_once_a_minute(db, settings):
    from datetime import timedelta

    from rltrain_service.auth import authenticate, list_keys

    row, secret = create_key(db, "dave")
    assert row.last_used_at is None
    authenticate(db, settings, secret)
    (first,) = [k.last_used_at for k in list_keys(db) if k.id == row.id]
    assert first is not None
    authenticate(db, settings, secret)  # within the minute: no write
    assert [k.last_used_at for k in list_keys(db) if k.id == row.id] == [first]
    with db.write() as session:  # a minute and more ago
        session.get(type(row), row.pk).last_used_at = first - timedelta(minutes=2)
    authenticate(db, settings, secret)
    (later,) = [k.last_used_at for k in list_keys(db) if k.id == row.id]
    assert later >= first
