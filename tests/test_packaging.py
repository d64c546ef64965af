"""An installed wheel (not only a checkout) carries what the service needs at run time: its migrations."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

from sqlalchemy import create_engine, inspect

REPO = Path(__file__).resolve().parents[1]


def test_a_wheel_install_creates_the_schema_with_its_own_migrations(tmp_path):
    # Built from a copy, so that no build/ left in the checkout can add stale files; no build isolation:
    # the venv's setuptools builds it, with no download.
    source = tmp_path / "source"
    shutil.copytree(REPO, source, symlinks=True, ignore=shutil.ignore_patterns(
        ".git", ".venv", "build", "dist", "*.egg-info", "__pycache__", ".pytest_cache", ".ruff_cache", "rltrain-data"))
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                            "-w", str(tmp_path / "dist"), str(source)], capture_output=True, text=True, timeout=240)
    assert built.returncode == 0, built.stderr
    (wheel,) = (tmp_path / "dist").glob("rltrain_service-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    versions = sorted(p.name for p in (REPO / "migrations" / "versions").glob("*.py"))
    assert "rltrain_service/migrations/env.py" in names
    assert "rltrain_service/migrations/script.py.mako" in names
    assert sorted(n.rsplit("/", 1)[1] for n in names if n.startswith("rltrain_service/migrations/versions/")) \
        == versions
    # The dashboard's page, scripts and vendored chart library (with its licence).
    static = REPO / "service" / "rltrain_service" / "dashboard" / "static"
    assert {f"rltrain_service/dashboard/static/{p.relative_to(static)}" for p in static.rglob("*") if p.is_file()} \
        <= set(names)
    assert "rltrain_service/dashboard/static/vendor/uplot-1.6.32/LICENSE" in names
    # Unpacked on its own path, ahead of the checkout, it migrates a fresh database from what it carries.
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    url = f"sqlite:///{tmp_path / 'fresh.db'}"
    code = ("import sys, rltrain_service.db.migrate as m; assert m.MIGRATIONS_DIR.is_relative_to(sys.argv[2]), "
            "m.MIGRATIONS_DIR; m.upgrade_to_head(sys.argv[1])")
    env = {**os.environ, "PYTHONPATH": str(site)}
    ran = subprocess.run([sys.executable, "-c", code, url, str(site)], env=env, capture_output=True, text=True,
                         cwd=tmp_path, timeout=120)
    assert ran.returncode == 0, ran.stderr
    engine = create_engine(url)
    assert {"jobs", "events", "checkpoints", "api_keys", "alembic_version"} <= set(inspect(engine).get_table_names())
    engine.dispose()


def test_the_sdk_never_imports_the_service():
    """One direction between the distributions: the service depends on the SDK, not the reverse."""
    offenders = [str(p.relative_to(REPO)) for p in (REPO / "clients").rglob("*.py")
                 if "rltrain_service" in p.read_text()]
    assert offenders == []
    code = ("import sys, rltrain, rltrain.cli, rltrain.policy, rltrain.checkpoint, rltrain.paths; "
            "print(sorted(m for m in sys.modules if m.startswith('rltrain_service')))")
    ran = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert ran.returncode == 0 and ran.stdout.strip() == "[]", ran.stdout + ran.stderr


def test_without_the_service_rltrain_says_which_package_has_the_server_commands(monkeypatch):
    from click.testing import CliRunner

    import rltrain.cli

    monkeypatch.setattr(rltrain.cli, "entry_points", lambda group: [])  # as in an SDK-only install
    result = CliRunner().invoke(rltrain.cli.main, ["serve"])
    assert result.exit_code == 2 and "pip install rltrain-service" in result.output
    assert "serve" not in CliRunner().invoke(rltrain.cli.main, ["--help"]).output.split("Commands:")[1]


def test_rltrain_service_is_its_own_console_script_with_the_server_commands():
    ran = subprocess.run([sys.executable, "-m", "rltrain_service.cli", "--help"], capture_output=True, text=True,
                         timeout=60)
    assert ran.returncode == 0 and all(c in ran.stdout for c in ("serve", "worker", "keys"))
    version = subprocess.run([sys.executable, "-m", "rltrain_service.cli", "--version"], capture_output=True,
                             text=True, timeout=60)
    assert version.stdout.strip() == "rltrain-service, version 0.1.0"
