"""The installed package on its own: it imports from outside the checkout without grpcio-tools,
ships the committed stubs, and its Client speaks the protocol (closed loop, bearer token, TLS)
to a small in-process Python server that records what it receives."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import threading
from concurrent import futures
from pathlib import Path

import grpc
import pytest
from grpc_health.v1 import health as health_lib
from grpc_health.v1 import health_pb2, health_pb2_grpc

import neuropilot_client
from neuropilot_client import Client, pb2, pb2_grpc

CLIENT = Path(__file__).resolve().parent.parent
PACKAGE = Path(neuropilot_client.__file__).resolve().parent


SITE = Path(sysconfig.get_paths()["purelib"]).resolve()


def test_package_is_the_installed_one_not_the_source_tree():
    assert PACKAGE == SITE / "neuropilot_client", PACKAGE
    assert PACKAGE != CLIENT / "neuropilot_client"


def test_imports_outside_the_checkout_without_grpcio_tools(tmp_path):
    code = """
import importlib.util, json, sys
sys.modules["grpc_tools"] = None  # any import of grpcio-tools now fails
import neuropilot_client
from neuropilot_client import (Client, DriveResult, RotationPlant, pb2, pb2_grpc, stubs,
                               world_from_movingai, world_from_ros)
assert stubs() == (pb2, pb2_grpc)
assert pb2_grpc.ControllerStub and pb2.ControlRequest(seq=1).seq == 1
print(json.dumps({
    "package": neuropilot_client.__file__,
    "pb2": pb2.__file__,
    "pb2_grpc": pb2_grpc.__file__,
    "top_level_neuropilot": importlib.util.find_spec("neuropilot") is not None,
    "path": sys.path,
}))
"""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    package = Path(got["package"]).resolve().parent
    assert package == PACKAGE == SITE / "neuropilot_client"
    assert str(CLIENT) not in got["path"]
    stubs_dir = package / "_proto" / "neuropilot" / "v1"
    assert Path(got["pb2"]).resolve() == stubs_dir / "controller_pb2.py"
    assert Path(got["pb2_grpc"]).resolve() == stubs_dir / "controller_pb2_grpc.py"
    # the stubs are a subpackage: nothing named `neuropilot` lands on the top level
    assert not got["top_level_neuropilot"]


def test_imports_and_makes_a_plant_without_the_sim_extra(tmp_path):
    code = """
import sys
for m in ("iceoryx2", "numpy", "mujoco", "matplotlib"):
    sys.modules[m] = None  # as if the sim extra were not installed
import neuropilot_client
from neuropilot_client import ShmPlant
plant = ShmPlant("no-extra", lambda q, u, dt: q, dim=2, controls=2, dt=0.01, initial=[0, 0])
try:
    plant.run()
except ImportError as e:
    print("import error:", e)
"""
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "import error:" in out.stdout and "sim" in out.stdout, out.stdout


def test_installed_stubs_are_the_committed_ones():
    committed = CLIENT / "neuropilot_client" / "_proto"
    installed = PACKAGE / "_proto"
    files = sorted(p.relative_to(committed) for p in committed.rglob("*.py"))
    assert files == sorted(p.relative_to(installed) for p in installed.rglob("*.py"))
    for rel in files:
        assert (installed / rel).read_bytes() == (committed / rel).read_bytes(), rel


class Recorder(pb2_grpc.ControllerServicer):
    """A stand-in server: records each call's metadata and requests. StreamControl moves along
    axis 0: reached once state[0] >= 3, stalled at once when the target is [-1]; with
    ``drain_from`` its replies say ``draining`` from that seq on. Sessions are named ``sid``."""

    def __init__(self, sid="s1", drain_from=None, reach=3.0):
        self.calls: list[tuple[str, dict]] = []
        self.requests: list = []
        self.lock = threading.Lock()
        self.sid = sid
        self.drain_from = drain_from
        self.reach = reach
        self.streamed = threading.Event()  # a StreamControl request came
        self.closed = threading.Event()  # a CloseSession came

    def _record(self, name, context):
        with self.lock:
            self.calls.append((name, dict(context.invocation_metadata())))

    def CreateSession(self, request, context):
        self._record("CreateSession", context)
        return pb2.SessionInfo(session_id=self.sid, dimensions=1, controls=1)

    def CloseSession(self, request, context):
        self._record("CloseSession", context)
        self.closed.set()
        return pb2.SessionInfo(session_id=request.session_id)

    def StreamControl(self, request_iterator, context):
        self._record("StreamControl", context)
        target = None
        for request in request_iterator:
            self.requests.append(request)
            self.streamed.set()
            if request.target:
                target = list(request.target)
            reached = request.state[0] >= self.reach
            draining = self.drain_from is not None and request.seq >= self.drain_from
            yield pb2.ControlReply(seq=request.seq, control=[1.0], reached=reached,
                                   distance_to_target=max(0.0, self.reach - request.state[0]),
                                   stalled=target == [-1.0], draining=draining)

    def Learn(self, request, context):
        self._record("Learn", context)
        for k in range(1, 4):
            yield pb2.LearnProgress(samples_done=min(k * 40, request.samples),
                                    samples_total=request.samples, done=k == 3)


def serve(port_setup, recorder=None):
    recorder = recorder or Recorder()
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    pb2_grpc.add_ControllerServicer_to_server(recorder, server)
    health = health_lib.HealthServicer()
    health.set("neuropilot.v1.Controller", health_pb2.HealthCheckResponse.SERVING)
    health_pb2_grpc.add_HealthServicer_to_server(health, server)
    port = port_setup(server)
    server.start()
    return server, port, recorder


@pytest.fixture
def fake():
    server, port, recorder = serve(lambda s: s.add_insecure_port("127.0.0.1:0"))
    yield f"127.0.0.1:{port}", recorder
    server.stop(grace=None)


def step(q, u, dt):
    return [q[0] + u[0] * dt]


def test_drive_sends_one_request_per_reply_in_order(fake):
    addr, recorder = fake
    with Client(addr) as client:
        run = client.drive("s1", [0.0], [3.0], step, 1.0, 100, send_time=True)
    assert run.reached and not run.stalled
    assert run.states == [[0.0], [1.0], [2.0], [3.0]] and run.steps == 3
    assert [r.seq for r in run.replies] == [0, 1, 2, 3] and run.final_distance == 0
    assert [r.seq for r in recorder.requests] == [0, 1, 2, 3]
    first, *rest = recorder.requests
    assert first.session_id == "s1" and list(first.target) == [3.0]
    assert all(not r.session_id and not r.target for r in rest)
    assert [r.time for r in recorder.requests] == [0.0, 1.0, 2.0, 3.0]


def test_drive_stops_at_max_steps_and_on_stalled(fake):
    addr, recorder = fake
    with Client(addr) as client:
        run = client.drive("s1", [0.0], [3.0], step, 0.5, 2)
        assert not run.reached and not run.stalled
        assert run.states == [[0.0], [0.5], [1.0]] and len(run.replies) == 3
        assert not any(r.HasField("time") for r in recorder.requests)
        run = client.drive("s1", [0.0], [-1.0], step, 1.0, 100)
        assert run.stalled and not run.reached and run.states == [[0.0]]


def test_token_is_sent_as_bearer_metadata_on_every_kind_of_call(fake):
    addr, recorder = fake
    with Client(addr, token="s3cret") as client:
        info = client.create_session(pb2.WorldSpec(), pb2.PlantSpec())  # unary
        client.drive(info.session_id, [0.0], [1.0], step, 1.0, 10)  # bidirectional stream
        progress = list(client.learn(info.session_id, 100, seed=1))  # server stream
        assert progress[-1].done and not any(p.done for p in progress[:-1])
        assert client.close(info.session_id).session_id == "s1"
    assert [name for name, _ in recorder.calls] == ["CreateSession", "StreamControl", "Learn", "CloseSession"]
    assert all(md.get("authorization") == "Bearer s3cret" for _, md in recorder.calls), recorder.calls
    recorder.calls.clear()
    with Client(addr) as client:
        client.create_session(pb2.WorldSpec(), pb2.PlantSpec())
    assert "authorization" not in recorder.calls[0][1]


def test_every_call_of_a_session_carries_one_x_session_id_from_its_creation_on(fake):
    addr, recorder = fake
    with Client(addr) as client:
        info = client.create_session(pb2.WorldSpec(), pb2.PlantSpec())
        client.drive(info.session_id, [0.0], [1.0], step, 1.0, 10)
        list(client.learn(info.session_id, 100))
        client.close(info.session_id)
        client.create_session(pb2.WorldSpec(), pb2.PlantSpec())
    names = [name for name, _ in recorder.calls]
    assert names == ["CreateSession", "StreamControl", "Learn", "CloseSession", "CreateSession"]
    keys = [md.get("x-session-id") for _, md in recorder.calls]
    # made by the client before CreateSession (a proxy must route the creation too), the same on
    # every call of the session, another for another session
    assert keys[0] is not None and len(keys[0]) == 32 and int(keys[0], 16) >= 0, keys
    assert keys[:4] == [keys[0]] * 4 and keys[4] != keys[0], keys


def test_a_draining_reply_moves_the_drive_to_the_other_replica_from_its_last_state():
    """A says ``draining`` from seq 2 on: the client creates the session on B and primes it with
    one tick while A still answers, then carries on on B from the last state, and closes A's."""
    a, b = Recorder("a1", drain_from=2, reach=30), Recorder("b1", reach=30)
    servers = [serve(lambda s: s.add_insecure_port("127.0.0.1:0"), r) for r in (a, b)]

    def slow_until_b_is_primed(q, u, dt):
        if len(a.requests) > 3:  # A's reply to seq 2 said draining; a step later B is primed
            assert b.streamed.wait(timeout=10)  # hang guard
        return step(q, u, dt)

    try:
        with Client([f"127.0.0.1:{port}" for _, port, _ in servers]) as client:
            client.wait_ready(timeout=30)
            info = client.create_session(pb2.WorldSpec(), pb2.PlantSpec())
            assert info.session_id == "a1"  # the first healthy replica in turn
            run = client.drive("a1", [0.0], [30.0], slow_until_b_is_primed, 0.5, 100)
            assert run.reached and run.failovers == 1
            n = len(a.requests)
            assert n >= 3 and [r.seq for r in a.requests] == list(range(n))
            prime, *driven = b.requests
            # the prime: B's session, the target, a state A was sent
            assert prime.session_id == "b1" and list(prime.target) == [30.0]
            assert list(prime.state) in [list(r.state) for r in a.requests]
            # then the drive, from the first state A did not answer, once, in order
            assert [r.seq for r in driven] == list(range(n, 61))
            assert driven[0].session_id == "b1" and list(driven[0].target) == [30.0]
            assert list(driven[0].state) == [0.5 * n]
            assert run.states == [[0.5 * k] for k in range(61)]
            assert [r.seq for r in run.replies] == list(range(61))
            assert a.closed.wait(timeout=10)  # the session left on A is closed
            # the client's id still finds the session, on B
            assert client.close("a1").session_id == "b1"
        assert [n for n, _ in b.calls] == ["CreateSession", "StreamControl", "StreamControl", "CloseSession"]
        assert [n for n, _ in a.calls] == ["CreateSession", "StreamControl", "CloseSession"]
        # one key for the session on both replicas, from its creation to its close
        keys = {md.get("x-session-id") for _, md in a.calls + b.calls}
        assert len(keys) == 1 and None not in keys, keys
    finally:
        for server, _, _ in servers:
            server.stop(grace=None)


def test_root_cert_makes_a_tls_channel(tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: no certificate for the TLS test")
    key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
         "-keyout", str(key), "-out", str(cert), "-subj", "/CN=localhost",
         "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"],
        check=True, capture_output=True, timeout=60)
    credentials = grpc.ssl_server_credentials([(key.read_bytes(), cert.read_bytes())])
    server, port, recorder = serve(lambda s: s.add_secure_port("127.0.0.1:0", credentials))
    try:
        for root in (cert, str(cert), cert.read_bytes()):
            with Client(f"127.0.0.1:{port}", token="t", root_cert=root) as client:
                assert client.create_session(pb2.WorldSpec(), pb2.PlantSpec(), timeout=30).session_id == "s1"
        assert len(recorder.calls) == 3
        assert all(md.get("authorization") == "Bearer t" for _, md in recorder.calls)
        with Client(f"127.0.0.1:{port}") as plaintext:
            with pytest.raises(grpc.RpcError) as e:
                plaintext.create_session(pb2.WorldSpec(), pb2.PlantSpec(), timeout=10)
            assert e.value.code() in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)
    finally:
        server.stop(grace=None)
