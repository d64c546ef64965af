"""What can be checked of ``docker/`` on machines that cannot build its image (no base images, no compose):
every command in the compose file parses with the real CLIs (ours and Ray's), every ``RLTRAIN_*`` variable
is a real setting, every service uses the one image and the one database URL, and the image runs as a
non-root user with a health check."""

from __future__ import annotations

import re

import click
import pytest
import yaml

from rltrain_service.cli import main as service_main
from rltrain_service.settings import Settings
from tests.serving import REPO

COMPOSE = yaml.safe_load((REPO / "docker" / "compose.yaml").read_text())
DOCKERFILE = (REPO / "docker" / "Dockerfile").read_text()
SERVICES = COMPOSE["services"]
OURS = {name: service for name, service in SERVICES.items() if name != "postgres"}


def _parse(command: click.Command, args: list[str]) -> None:
    """Parse ``args`` as the command line would, without running anything (a bad option raises)."""
    command.make_context(command.name or "cmd", list(args), resilient_parsing=False)


@pytest.mark.parametrize("name", sorted(OURS))
def test_each_command_parses_with_the_real_cli(name):
    program, *args = OURS[name]["command"]
    if program == "rltrain":
        sub, *rest = args
        command = service_main.commands[sub]
        _parse(command, rest)
    else:
        from ray.scripts.scripts import start

        assert program == "ray" and args[0] == "start"
        _parse(start, args[1:])


def test_every_rltrain_variable_is_a_setting_and_the_database_is_shared():
    fields = {f"RLTRAIN_{name.upper()}" for name in Settings.model_fields}
    urls = set()
    for service in OURS.values():
        env = service.get("environment", {})
        unknown = {key for key in env if key.startswith("RLTRAIN_") and key not in fields}
        assert not unknown, unknown
        urls.add(env["RLTRAIN_DATABASE_URL"])
        assert service["image"] == "rltrain:local"
    assert len(urls) == 1 and next(iter(urls)).startswith("postgresql+psycopg://")


def test_the_profiles_a_local_one_and_a_ray_one():
    by_profile: dict[str, set[str]] = {}
    for name, service in SERVICES.items():
        for profile in service.get("profiles", ["(always)"]):
            by_profile.setdefault(profile, set()).add(name)
    assert by_profile["(always)"] == {"postgres", "api"}
    assert by_profile["local"] == {"worker"}
    assert by_profile["ray"] == {"ray-head", "ray-node", "ray-claimer"}
    head_port = SERVICES["ray-head"]["command"][SERVICES["ray-head"]["command"].index("--port") + 1]
    assert head_port != "6379"  # Redis's
    assert f"ray-head:{head_port}" in SERVICES["ray-claimer"]["command"]


def test_the_image_runs_as_a_non_root_user_with_a_health_check():
    users = re.findall(r"^USER\s+(\S+)", DOCKERFILE, re.MULTILINE)
    assert users and users[-1] not in ("root", "0")
    assert re.search(r"^HEALTHCHECK .*\n?.*/healthz", DOCKERFILE, re.MULTILINE)
    assert SERVICES["api"]["ports"] == ["8000:8000"]
    for name in ("worker", "ray-node", "ray-claimer"):  # no API in these containers
        assert SERVICES[name]["healthcheck"] == {"disable": True}
