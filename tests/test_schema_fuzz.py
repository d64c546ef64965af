"""Schemathesis over the OpenAPI document, with all of its checks: a bounded number of examples per
operation, then a stateful run that follows the document's links (submit a job, then read, pause,
resume, cancel it and its metrics, events and checkpoints). Runs against the real app on a fresh SQLite
database, with a real key."""

from __future__ import annotations

import atexit
import shutil
import sys
import tempfile
from pathlib import Path

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck
from hypothesis import settings as hypothesis_settings
from hypothesis.internal import lambda_sources
from schemathesis.config import SchemathesisConfig
from sqlalchemy import text

from rltrain_service.api.app import create_app
from rltrain_service.auth import create_key
from rltrain_service.db.engine import Database
from rltrain_service.db.migrate import upgrade_to_head
from rltrain_service.settings import Settings

if sys.version_info[:2] == (3, 11):
    # CPython 3.11's ast.parse raises "SystemError: AST constructor recursion depth mismatch" now and then
    # (python/cpython#106905; on 3.11.7 here about one collection of the suite in five, whatever the
    # hash seed), and hypothesis parses a module's source to describe a lambda in a strategy's repr,
    # which schemathesis builds while pytest collects this file: a fresh clone's CI run failed so. The
    # description is only text in a repr; a failed one reads as hypothesis's own "<unknown>".
    _describe_lambda = lambda_sources.lambda_description

    def _described_or_unknown(f):  # type: ignore[no-untyped-def]
        try:
            return _describe_lambda(f)
        except SystemError:
            return "lambda: <unknown>"

    lambda_sources.lambda_description = _described_or_unknown

EXAMPLES = 15

# Every check schemathesis has. One expectation is widened, for one reason JSON Schema cannot state: a
# job's agent must handle its env's spaces and its hyperparameters are the agent's own (both checked by
# the server, 422 naming the field), so a body valid by the document alone may still be refused.
CONFIG = SchemathesisConfig.from_dict({"checks": {"positive_data_acceptance": {
    "expected-statuses": ["2xx", "401", "404", "409", "422", "429"]}}})


# The app is built at import, so that schemathesis can read its document over ASGI when it collects the
# tests. Reading it runs the app's lifespan once, whose sweep runner reads the database at once: the
# schema is there first (else collection logged "no such table: sweeps").
DATA_DIR = Path(tempfile.mkdtemp(prefix="rltrain-fuzz-"))
atexit.register(shutil.rmtree, DATA_DIR, ignore_errors=True)
DATABASE_URL = f"sqlite:///{DATA_DIR / 'fuzz.db'}"
upgrade_to_head(DATABASE_URL)
APP = create_app(Settings(data_dir=DATA_DIR, database_url=DATABASE_URL, max_submissions_per_minute=100_000,
                          max_active_jobs_per_user=100_000))
schema = schemathesis.openapi.from_asgi("/openapi.json", APP, config=CONFIG)


@pytest.fixture(scope="module")
def auth():
    """A real key on the migrated database, the app's lifespan running."""
    db = Database(DATABASE_URL)
    key = create_key(db, "fuzzer")[1]
    db.dispose()
    with TestClient(APP):  # runs the lifespan: the database and the event feed
        yield {"Authorization": f"Bearer {key}"}


@schema.parametrize()
@hypothesis_settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck),
                     derandomize=True)
def test_every_operation_passes_every_check(case, auth):
    case.call_and_validate(headers=auth)


def test_stateful_links_pass_every_check(auth):
    class Workflow(schema.as_state_machine()):  # type: ignore[misc]
        def setup(self):
            # Every run starts from an empty queue and no sweep, so a replayed run meets the state it was drawn in.
            db = Database(DATABASE_URL)
            with db.write() as session:
                for table in ("sweep_trials", "sweeps", "events", "checkpoint_blobs", "checkpoints", "jobs", "groups"):
                    session.execute(text(f"DELETE FROM {table}"))
            db.dispose()

        def get_call_kwargs(self, case):
            return {"headers": auth}

    Workflow.run(settings=hypothesis_settings(max_examples=25, stateful_step_count=6, deadline=None, database=None,
                                              suppress_health_check=list(HealthCheck), derandomize=True))
