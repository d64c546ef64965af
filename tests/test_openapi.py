"""The OpenAPI document describes what the server does: its error body for every error status, the
bearer scheme, the catalogues as enums; the docs pages work offline."""

from __future__ import annotations

import re

from rltrain_service.agents.registry import AGENTS
from rltrain_service.envs.catalog import ENVIRONMENTS

API = "/api/v1"


def test_every_error_status_is_documented_with_the_error_body(app):
    schema = app.openapi()
    assert "HTTPValidationError" not in schema["components"]["schemas"]
    for path, item in schema["paths"].items():
        for method, operation in item.items():
            responses = operation["responses"]
            errors = {status: r for status, r in responses.items() if not status.startswith("2")}
            if path.startswith(API):
                assert {"401", "422"} <= set(errors), (method, path)
            if path.startswith(API):
                assert "503" in errors, (method, path)
            for status, response in errors.items():
                ref = response["content"]["application/json"]["schema"]["$ref"]
                expected = "Health" if (path, status) == ("/healthz", "503") else "ErrorBody"  # a health answer
                assert ref == f"#/components/schemas/{expected}", (method, path, status)
    jobs = schema["paths"][f"{API}/jobs"]["post"]["responses"]
    assert {"409", "413", "415", "429"} <= set(jobs)
    assert {"404", "409"} <= set(schema["paths"][f"{API}/jobs/{{job_id}}/cancel"]["post"]["responses"])


def test_a_bearer_scheme_guards_every_api_operation(app):
    schema = app.openapi()
    assert schema["components"]["securitySchemes"]["apiKey"] == {
        **schema["components"]["securitySchemes"]["apiKey"], "type": "http", "scheme": "bearer"}
    for path, item in schema["paths"].items():
        for operation in item.values():
            assert (operation.get("security") == [{"apiKey": []}]) == path.startswith(API), path


def test_agent_and_env_are_enums_of_the_catalogues_and_limits_are_this_servers(app, settings):
    create = app.openapi()["components"]["schemas"]["JobCreate"]["properties"]
    assert create["agent"]["enum"] == sorted(AGENTS) and create["env"]["enum"] == sorted(ENVIRONMENTS)
    integer = next(o for o in create["total_timesteps"]["anyOf"] if o["type"] == "integer")
    assert integer["maximum"] == settings.max_total_timesteps


def test_a_created_job_links_to_the_operations_on_it(app):
    links = app.openapi()["paths"][f"{API}/jobs"]["post"]["responses"]["201"]["links"]
    assert {"get_job", "cancel_job", "get_metrics"} <= set(links)
    assert links["get_job"]["parameters"] == {"job_id": "$response.body#/id"}


def test_docs_and_redoc_load_their_assets_from_this_server(api):
    for page in ("/docs", "/redoc"):
        html = api.get(page)
        assert html.status_code == 200
        sources = re.findall(r'(?:src|href)="([^"]+)"', html.text)
        assert sources and all(s.startswith("/") for s in sources), (page, sources)  # no CDN, no other origin
        for source in sources:
            if source != "/openapi.json":
                asset = api.get(source)
                assert asset.status_code == 200 and len(asset.content) > 1000, source
    assert api.get("/openapi.json").json()["info"]["title"] == "rltrain"


def test_a_non_json_body_is_415_naming_the_content_type(api):
    response = api.post(f"{API}/jobs", content=b'{"agent": "dqn"}', headers={"content-type": "text/plain"})
    assert response.status_code == 415
    body = response.json()["error"]
    assert body["code"] == "unsupported_media_type" and "application/json" in body["message"]
    assert "text/plain" in body["message"]


def test_an_unknown_query_parameter_is_422_naming_it_and_what_the_operation_takes(api):
    response = api.get(f"{API}/jobs", params={"statuz": "queued"})
    assert response.status_code == 422
    body = response.json()["error"]
    assert body["detail"][0]["loc"] == ["query", "statuz"] and "status" in body["message"]
    assert api.get(f"{API}/jobs", params={"status": "queued", "limit": 5}).status_code == 200
