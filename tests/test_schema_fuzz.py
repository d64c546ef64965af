"""Schemathesis over the OpenAPI schema, a bounded number of examples per operation: no 5xx, and every
documented response matches its schema. Runs against the real app on a fresh SQLite database."""

from __future__ import annotations

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck
from hypothesis import settings as hypothesis_settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import response_schema_conformance

from rltrain_service.api.app import create_app
from rltrain_service.auth import create_key
from rltrain_service.db.engine import Database
from rltrain_service.db.migrate import upgrade_to_head
from rltrain_service.settings import Settings

EXAMPLES = 15

# The schema comes from the app itself (no server, no database needed to build it).
schema = schemathesis.openapi.from_dict(create_app(Settings(database_url="sqlite://")).openapi())


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    """The real app on a fresh SQLite file, with a real key, lifespan running."""
    tmp = tmp_path_factory.mktemp("fuzz")
    url = f"sqlite:///{tmp / 'fuzz.db'}"
    upgrade_to_head(url)
    db = Database(url)
    key = create_key(db, "fuzzer")[1]
    db.dispose()
    app = create_app(Settings(data_dir=tmp, database_url=url, max_submissions_per_minute=100_000,
                              max_active_jobs_per_user=100_000))
    with TestClient(app, headers={"Authorization": f"Bearer {key}"}) as test_client:
        yield test_client


@schema.parametrize()
@hypothesis_settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck),
                     derandomize=True)
def test_no_server_errors_and_responses_match_the_schema(case, client):
    kwargs = case.as_transport_kwargs(base_url="http://testserver")
    allowed = ("method", "url", "headers", "params", "json", "content")
    response = client.request(**{k: v for k, v in kwargs.items() if k in allowed})
    case.validate_response(response, checks=[not_a_server_error, response_schema_conformance])
