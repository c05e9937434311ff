"""Fixtures of the shared-memory and physics tests: the server binary, a free port, a running
``neuropilot serve``, unique plant names."""

from __future__ import annotations

import itertools
import os
import signal
import socket
import subprocess
from pathlib import Path

import grpc
import pytest

REPO = Path(__file__).resolve().parent.parent.parent.parent
_names = itertools.count()


def _binary() -> Path:
    env = os.environ.get("NEUROPILOT_BIN")
    if env:
        return Path(env)
    path = REPO / "target" / "debug" / "neuropilot"
    if not path.exists():
        subprocess.run(["cargo", "build", "--bin", "neuropilot"], cwd=REPO, check=True)
    return path


@pytest.fixture(scope="session")
def neuropilot_bin() -> Path:
    """The server binary (``$NEUROPILOT_BIN``, else the workspace's debug build)."""
    return _binary()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def plant_name(request) -> str:
    """A plant name no other test (or run) uses."""
    return f"pytest-{os.getpid()}-{next(_names)}"


@pytest.fixture(scope="module")
def serve(neuropilot_bin, tmp_path_factory):
    """A ``neuropilot serve`` on a free port for the module's tests: its address."""
    from neuropilot_client import Client

    addr = f"127.0.0.1:{_free_port()}"
    log = tmp_path_factory.mktemp("serve") / "serve.log"
    with open(log, "w") as sink:
        proc = subprocess.Popen([str(neuropilot_bin), "serve", "--listen", addr], stdout=sink, stderr=sink)
    with Client(addr) as client:
        try:
            client.wait_ready(timeout=60)
        except grpc.FutureTimeoutError:
            proc.kill()
            proc.wait()
            pytest.fail(f"neuropilot serve did not come up on {addr}:\n{log.read_text()}")
    yield addr
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)


@pytest.fixture
def fleet_robot():
    """What the fleet tests drive: an open 32 x 32 map over [0, 32]^2, a holonomic plant of
    radius 1.5 (its control is its velocity), and its Euler step."""
    from neuropilot_client import pb2

    world = pb2.WorldSpec(lower=[0, 0], upper=[32, 32], cells=[32, 32])
    plant = pb2.PlantSpec(linear=pb2.LinearPlant(controls=2, f=[1, 0, 0, 1]), radius=1.5)

    def euler(q, u, dt):
        return [q[i] + dt * u[i] for i in range(2)]

    return world, plant, euler
