"""``serve`` with more API processes (``RLTRAIN_API_PROCESSES``, api/processes.py): each on its own socket
of one port, connections spread over them, one budget, a dead one replaced, none outliving ``serve``."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest

from tests.factories import gridworld_spec
from tests.serving import AUTH, start_server
from tests.test_chaos import wait_until
from tests.test_shutdown import alive, children

pytestmark = pytest.mark.timeout(180)


def _tcp_sockets(port: int, state: str) -> set[str]:
    """Inodes of this machine's IPv4 TCP sockets whose local port is ``port``, in ``state`` (/proc/net/tcp:
    0A listening, 01 established)."""
    found = set()
    with open("/proc/net/tcp") as f:
        for line in f.readlines()[1:]:
            fields = line.split()
            if int(fields[1].split(":")[1], 16) == port and fields[3] == state:
                found.add(fields[9])
    return found


def _socket_inodes(pid: int) -> set[str]:
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    return inodes


def _api_children(server) -> list[int]:
    """serve's children that hold a listening socket of its port: its extra API processes."""
    listening = _tcp_sockets(server.port, "0A")
    return [pid for pid in children(server.proc.pid) if alive(pid) and _socket_inodes(pid) & listening]


def test_two_api_processes_share_the_port_the_connections_and_the_budget(tmp_path):
    server = start_server(tmp_path, workers=1, RLTRAIN_API_PROCESSES="2", RLTRAIN_MAX_SUBMISSIONS_PER_MINUTE="5")
    clients = [httpx.Client(base_url=server.url, headers=AUTH, timeout=30) for _ in range(16)]
    try:
        (extra,) = wait_until(lambda: len(a := _api_children(server)) == 1 and a, timeout=30)
        assert len(_tcp_sockets(server.port, "0A")) == 2  # one socket per process
        for client in clients:  # 16 connections, kept open
            assert client.get("/healthz").status_code == 200
        established = _tcp_sockets(server.port, "01")
        assert _socket_inodes(server.proc.pid) & established, "serve itself answered none of the connections"
        assert _socket_inodes(extra) & established, "the second API process answered none of the connections"
        with ThreadPoolExecutor(8) as pool:
            codes = list(pool.map(lambda c: c.post("/api/v1/jobs", json=gridworld_spec()).status_code, clients))
        assert sorted(codes) == [201] * 5 + [429] * 11  # one budget, whichever process took the request
        jobs = clients[0].get("/api/v1/jobs").json()["data"]
        assert len(jobs) == 5
        wait_until(lambda: all(clients[0].get(f"/api/v1/jobs/{j['id']}").json()["status"] == "succeeded"
                               for j in jobs), timeout=60)
    finally:
        for client in clients:
            client.close()
        server.stop()
    assert server.proc.returncode == 0
    assert not alive(extra)


def test_a_killed_api_process_is_replaced_on_its_socket(tmp_path):
    server = start_server(tmp_path, workers=0, RLTRAIN_API_PROCESSES="2")
    try:
        (extra,) = wait_until(lambda: len(a := _api_children(server)) == 1 and a, timeout=30)
        os.kill(extra, signal.SIGKILL)
        (replacement,) = wait_until(lambda: len(a := [p for p in _api_children(server) if p != extra]) == 1 and a,
                                    timeout=30)
        assert len(_tcp_sockets(server.port, "0A")) == 2
        for _ in range(16):  # new connections, hashed over both sockets: every one answered
            assert httpx.get(f"{server.url}/healthz", timeout=30).status_code == 200
        assert alive(replacement)
    finally:
        server.stop()


def test_kill_9_of_serve_ends_its_api_processes(tmp_path):
    server = start_server(tmp_path, workers=0, RLTRAIN_API_PROCESSES="3")
    try:
        extras = wait_until(lambda: len(a := _api_children(server)) == 2 and a, timeout=30)
        os.kill(server.proc.pid, signal.SIGKILL)
        server.proc.wait(10)
        wait_until(lambda: not any(alive(pid) for pid in extras), timeout=15)
    finally:
        server.stop()


def test_a_port_in_use_is_refused_before_anything_starts(tmp_path):
    (tmp_path / "a").mkdir()
    first = start_server(tmp_path / "a", workers=0, RLTRAIN_API_PROCESSES="2")
    try:
        env = {**os.environ, "RLTRAIN_DATA_DIR": str(tmp_path / "b"), "RLTRAIN_API_PROCESSES": "2"}
        second = subprocess.run([sys.executable, "-m", "rltrain.cli", "serve", "--port", str(first.port),
                                 "--workers", "1"], env=env, capture_output=True, text=True, timeout=60)
        assert second.returncode != 0
        assert f"cannot listen on 127.0.0.1:{first.port}" in second.stderr
    finally:
        first.stop()
