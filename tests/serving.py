"""Starting and stopping a real ``rltrain serve`` subprocess for end-to-end tests."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

REPO = Path(__file__).resolve().parents[1]
OPERATOR_KEY = "rlt_test-operator-key-for-e2e-at-least-32-chars"
AUTH = {"Authorization": f"Bearer {OPERATOR_KEY}"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Server:
    data_dir: Path
    port: int
    workers: int
    extra_env: dict
    proc: subprocess.Popen | None = None
    database: str | None = None  # a database URL (PostgreSQL); default SQLite under data_dir

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def database_url(self) -> str:
        return self.database or f"sqlite:///{self.data_dir / 'rltrain.db'}"

    def start(self, timeout: float = 60.0) -> Server:
        env = {
            **os.environ,
            "RLTRAIN_DATA_DIR": str(self.data_dir),
            "RLTRAIN_PLUGINS": json.dumps(["tests.plugins.faulty_agent"]),
            "RLTRAIN_HEARTBEAT_INTERVAL": "0.2",
            "RLTRAIN_POLL_INTERVAL": "0.1",
            "RLTRAIN_EVENTS_POLL_INTERVAL": "0.05",
            "PYTHONPATH": str(REPO),
            "RLTRAIN_API_KEY": OPERATOR_KEY,
            # Each worker's warm-up trains every built-in agent for a few seconds of CPU at every start: the
            # e2e module server of tests/test_e2e.py keeps it, as users run it; the rest start without.
            "RLTRAIN_WARM_UP": "false",
            **self.extra_env,
        }
        env.pop("RLTRAIN_DATABASE_URL", None)
        if self.database:
            env["RLTRAIN_DATABASE_URL"] = self.database
        self.log = open(self.data_dir / "serve.log", "a")
        # its own session, so the test can kill serve and its workers together
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "rltrain.cli", "serve", "--port", str(self.port), "--workers", str(self.workers)],
            env=env, stdout=self.log, stderr=subprocess.STDOUT, cwd=self.data_dir, start_new_session=True)
        deadline = time.monotonic() + timeout
        while True:
            try:
                if httpx.get(f"{self.url}/healthz", timeout=1).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"serve did not start:\n{(self.data_dir / 'serve.log').read_text()}")
            time.sleep(0.2)

    def kill_all(self) -> None:
        """SIGKILL serve and every worker process at once."""
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)
        self.log.close()

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.kill_all()
        finally:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)  # any worker left behind
            except ProcessLookupError:
                pass
            self.log.close()


def start_server(data_dir: Path, workers: int = 2, database: str | None = None, **extra_env: str) -> Server:
    return Server(data_dir, free_port(), workers, extra_env, database=database).start()


def module_server(name: str, workers: int = 2, **extra_env: str):
    """A module-scoped ``server`` fixture: one real ``serve`` (in a fresh data dir) for a module's tests."""

    @pytest.fixture(scope="module")
    def server(tmp_path_factory):
        running = start_server(tmp_path_factory.mktemp(name), workers=workers, **extra_env)
        yield running
        running.stop()

    return server
