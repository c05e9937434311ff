"""ShmPlant, the Python side of the shared-memory protocol, against the Rust side: the layouts
against ``neuropilot export wire``, and numpy plants driven and learned by a real ``neuropilot
serve`` (Drive and Learn with ``shm_plant``)."""

from __future__ import annotations

import ctypes
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import grpc
import numpy as np
import pytest

from neuropilot_client import Client, ShmPlant, pb2
from neuropilot_client import shm

ROTATION = pb2.PlantSpec(rotation=pb2.RotationPlant(alpha_max=math.pi / 2))
UNIT_SQUARE = pb2.WorldSpec(lower=[0, 0], upper=[1, 1], cells=[20, 20])


class NumpyRotationPlant:
    """The paper's rotation plant (Eq. 17) in numpy, written here independently of the
    package's ``RotationPlant``: q' = R(alpha(q)) f0 u, alpha = 2 alpha_max (0.5 - |q - c|)."""

    F0 = np.array([[1.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, -1.0]])

    def __init__(self, alpha_max=math.pi / 2):
        self.alpha_max = alpha_max

    def velocity(self, q, u):
        d = np.hypot(q[0] - 0.5, q[1] - 0.5)
        a = 2 * self.alpha_max * (0.5 - d) if d < 0.5 else 0.0
        r = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        return r @ self.F0 @ np.asarray(u)

    def step(self, q, u, dt):
        q = np.asarray(q, float)
        k1 = self.velocity(q, u)
        k2 = self.velocity(q + dt / 2 * k1, u)
        k3 = self.velocity(q + dt / 2 * k2, u)
        k4 = self.velocity(q + dt * k3, u)
        return q + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def wire(neuropilot_bin) -> dict:
    out = subprocess.run([str(neuropilot_bin), "export", "wire"], capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def test_the_python_layouts_are_the_rust_ones(neuropilot_bin):
    w = wire(neuropilot_bin)
    from iceoryx2 import get_type_name  # the Rust names iceoryx2 gives ctypes ("u64", "f64")

    for name, cls in (("PlantState", shm.PlantState), ("ControlMsg", shm.ControlMsg)):
        rust = w["payloads"][name]
        assert cls.type_name() == rust["type_name"]
        assert ctypes.sizeof(cls) == rust["size"]
        assert ctypes.alignment(cls) == rust["align"]
        assert [f[0] for f in cls._fields_] == [f["name"] for f in rust["fields"]]
        for (fname, ftype), f in zip(cls._fields_, rust["fields"]):
            assert getattr(cls, fname).offset == f["offset"], (name, fname)
            assert getattr(cls, fname).size == f["size"], (name, fname)
            element, count = (ftype._type_, ftype._length_) if hasattr(ftype, "_length_") else (ftype, 1)
            assert (get_type_name(element), count) == (f["type"], f["count"]), (name, fname)
    assert {k: v.replace("{name}", "p1") for k, v in w["services"].items()} == shm.service_names("p1")
    assert w["pubsub"] == shm.PUBSUB
    assert w["control_pubsub"] == shm.CONTROL_PUBSUB
    assert w["event"] == shm.EVENT
    assert w["events"] == {
        "to_plant": {"control": shm.EVENT_CONTROL, "ping": shm.EVENT_PING},
        "from_plant": {"state": shm.EVENT_STATE, "pong": shm.EVENT_PONG},
    }
    assert w["status"] == {"heartbeat": shm.HEARTBEAT, "holding": shm.HOLDING, "stopping": shm.STOPPING}
    assert w["flags"] == {"reached": shm.REACHED, "reset": shm.RESET}
    assert w["limits"] == {
        "max_dim": shm.MAX_DIM,
        "max_controls": shm.MAX_CONTROLS,
        "max_name_len": shm.MAX_NAME_LEN,
    }
    uid = str(os.geteuid())
    assert w["iceoryx2"]["dir_env"] == shm.SHM_DIR_ENV
    assert w["iceoryx2"]["dir_mode"] == 0o700
    if not os.environ.get(shm.SHM_DIR_ENV):
        assert w["iceoryx2"]["dir_default"].replace("{uid}", uid) == shm.shm_dir()
    assert w["iceoryx2"]["prefix"].replace("{uid}", uid) == shm.shm_prefix()
    assert w["plant_defaults"] == {
        "heartbeat_ms": round(shm.DEFAULT_HEARTBEAT * 1000),
        "controller_timeout_ms": round(shm.DEFAULT_CONTROLLER_TIMEOUT * 1000),
    }


def test_names_follow_the_rust_rule():
    for bad in ["", "a/b", "a b", ".hidden", "-x", "ü", "x" * 65]:
        with pytest.raises(ValueError):
            shm.validate_name(bad)
    shm.validate_name("arm-1.sim_2")


class Watcher:
    """Subscribes to a plant's state service from this process, as a controller would (but
    commands nothing), recording every state with the time it was published."""

    def __init__(self, name):
        import iceoryx2 as iox2

        self.iox2 = iox2
        self.node = iox2.NodeBuilder.new().config(shm.iceoryx2_config(iox2)).create(iox2.ServiceType.Ipc)
        names = shm.service_names(name)
        b = self.node.service_builder(iox2.ServiceName.new(names["state"])).publish_subscribe(shm.PlantState)
        for k, v in shm.PUBSUB.items():
            b = getattr(b, k)(v)
        self.sub = b.open_or_create().subscriber_builder().create()
        self.seen = []

    def poll(self):
        while True:
            s = self.sub.receive()
            if s is None:
                return self.seen
            self.seen.append(shm.PlantState.from_buffer_copy(s.payload().contents))
            s.delete()


BUSY_PLANT = """
import sys, time
from neuropilot_client import ShmPlant
name = sys.argv[1]
with ShmPlant(name, lambda q, u, dt: q, dim=2, controls=4, dt=0.01, initial=[0.3, 0.4]) as p:
    print("ready", flush=True)
    sys.stdin.readline()
    # the program computes in Python for 0.6 s while its plant serves on a thread
    t_end = time.monotonic() + 0.6
    x = 0
    while time.monotonic() < t_end:
        x += sum(i * i for i in range(1000))
    print("placed", p.place([0.7, 0.2]), flush=True)
    sys.stdin.readline()
print(repr(p.report), flush=True)
"""


def test_heartbeats_keep_coming_while_the_program_computes_and_place_publishes_the_next_step(plant_name):
    proc = subprocess.Popen(
        [sys.executable, "-c", BUSY_PLANT, plant_name], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "ready"
        watch = Watcher(plant_name)
        proc.stdin.write("go\n")
        proc.stdin.flush()
        # a reader of its own, so that polling never waits on the plant process's output
        lines = []
        reader = threading.Thread(target=lambda: lines.append(proc.stdout.readline()))
        reader.start()
        while reader.is_alive():
            watch.poll()
            time.sleep(0.002)  # polling pace: the subscriber buffers 4 states, heartbeats are 10 ms apart
        t_placed = time.monotonic()
        while time.monotonic() < t_placed + 0.05:
            watch.poll()
            time.sleep(0.002)
        proc.stdin.write("stop\n")
        proc.stdin.flush()
        report = eval(proc.stdout.readline())  # noqa: S307 - our own child's repr of a dict
        proc.wait(timeout=30)
        states = watch.poll()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert lines[0].startswith("placed [0.7, 0.2]"), lines
    beats = [s for s in states if s.status & shm.HEARTBEAT]
    assert len(beats) >= 30, len(beats)
    stamps = [s.timestamp_ns for s in states]
    gaps_ms = [(b - a) / 1e6 for a, b in zip(stamps, stamps[1:])]
    assert max(gaps_ms) <= 50.0, max(gaps_ms)
    # a plant nobody commands holds still: its heartbeats say HOLDING once the timeout passed
    assert all(s.status & shm.HOLDING for s in beats if (s.timestamp_ns - stamps[0]) > 0.3e9)
    # place: seq + 1, time unchanged, the placed state; then heartbeats repeat it
    after = [s for s in states if list(s.state[:2]) == [0.7, 0.2]]
    first = after[0]
    before = states[states.index(first) - 1]
    assert first.seq == before.seq + 1 and first.time == before.time and not first.status & shm.HEARTBEAT
    assert first.pid == proc.pid and first.dim == 2 and first.controls == 4
    assert report["placements"] == 1 and report["steps"] == 0 and report["exit"] == "signal"
    assert report["heartbeats"] >= 30
    # the last word is STOPPING
    assert states[-1].status & shm.STOPPING


def test_a_second_plant_of_the_same_name_is_refused(plant_name):
    plant = NumpyRotationPlant()
    with ShmPlant(plant_name, plant.step, dim=2, controls=4, dt=0.01, initial=[0.3, 0.4]):
        code = textwrap.dedent(
            f"""
            from neuropilot_client import ShmPlant
            from neuropilot_client.shm import PlantAlreadyRunning
            try:
                ShmPlant({plant_name!r}, lambda q, u, dt: q, dim=2, controls=4, dt=0.01,
                         initial=[0.1, 0.1]).start()
            except PlantAlreadyRunning as e:
                print("refused:", e)
            """
        )
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert "refused:" in out.stdout and str(os.getpid()) in out.stdout, out.stdout + out.stderr


def test_a_numpy_plant_reaches_the_target_with_drive(serve, plant_name):
    plant = NumpyRotationPlant()
    with Client(serve) as client:
        info = client.create_session(UNIT_SQUARE, ROTATION)
        with ShmPlant(plant_name, plant.step, dim=2, controls=4, dt=0.01, initial=[0.9, 0.9]) as p:
            steps = list(
                client.stub.Drive(pb2.DriveRequest(session_id=info.session_id, target=[0.1, 0.1], shm_plant=plant_name))
            )
            state = p.state
    assert steps[-1].reply.reached, steps[-1]
    # the plant owns the start and the clock: the first step is the initial state at time 0
    assert list(steps[0].state) == [0.9, 0.9] and steps[0].time == 0.0
    assert math.dist(state, [0.1, 0.1]) <= info.tolerance + 1e-9
    assert p.report["steps"] >= len(steps) - 1 and p.report["controls_applied"] >= len(steps) - 1


PLANT_SCRIPT = """
import math, sys, time
import numpy as np
from neuropilot_client import ShmPlant
F0 = np.array([[1.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, -1.0]])
def step(q, u, dt):
    time.sleep(0.002)  # a slow simulator: the drive is still running when it is killed
    return np.asarray(q) + dt * (F0 @ np.asarray(u))
print("ready", flush=True)
ShmPlant(sys.argv[1], step, dim=2, controls=4, dt=0.01, initial=[0.9, 0.9]).run()
"""


def test_killing_the_plant_process_mid_drive_ends_the_stream_unavailable(serve, plant_name):
    proc = subprocess.Popen([sys.executable, "-c", PLANT_SCRIPT, plant_name], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        with Client(serve) as client:
            world = pb2.WorldSpec(lower=[0, 0], upper=[1, 1], cells=[20, 20])
            info = client.create_session(world, pb2.PlantSpec(linear=pb2.LinearPlant(controls=4)))
            stream = client.stub.Drive(
                pb2.DriveRequest(session_id=info.session_id, target=[0.1, 0.1], shm_plant=plant_name), timeout=60
            )
            seen = 0
            with pytest.raises(grpc.RpcError) as err:
                for _ in stream:
                    seen += 1
                    if seen == 5:
                        proc.send_signal(signal.SIGKILL)
            assert err.value.code() == grpc.StatusCode.UNAVAILABLE, err.value
            assert seen >= 5
            # the server serves on
            assert client.stub.GetSession(pb2.SessionRef(session_id=info.session_id)).session_id == info.session_id
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()


def test_learn_against_a_python_plant_completes_and_its_observed_error_falls(serve, plant_name):
    plant = NumpyRotationPlant()
    with Client(serve) as client:
        world = pb2.WorldSpec(lower=[0, 0], upper=[1, 1], cells=[12, 12])
        info = client.create_session(world, ROTATION)
        with ShmPlant(plant_name, plant.step, dim=2, controls=4, dt=0.01, initial=[0.5, 0.5]) as p:
            progress = list(client.learn(info.session_id, 600, seed=3, shm_plant=plant_name, report_every=100))
        after = client.stub.GetSession(pb2.SessionRef(session_id=info.session_id))
    assert [m.samples_done for m in progress] == [100, 200, 300, 400, 500, 600, 600]
    assert progress[-1].done and after.commands == "learn-rpc"
    assert p.report["resets"] >= 600
    errs = [m.observed_error_deg for m in progress]
    # every message carries it; the last repeats the last report's; it falls as commands are learned
    assert all(math.isfinite(e) and 0 <= e <= 180 for e in errs)
    assert errs[-1] == errs[-2]
    assert errs[-1] < errs[0] - 5, errs
