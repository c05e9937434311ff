"""Runs the Python client against a real ``neuropilot serve`` process on a free port."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import grpc
import pytest

HERE = Path(__file__).resolve().parent
CLIENT = HERE.parent
REPO = CLIENT.parent.parent
sys.path.insert(0, str(CLIENT))

from neuropilot_client import stubs  # noqa: E402

import example_drive  # noqa: E402

pb2, pb2_grpc = stubs()


def binary() -> Path:
    env = os.environ.get("NEUROPILOT_BIN")
    if env:
        return Path(env)
    path = REPO / "target" / "debug" / "neuropilot"
    if not path.exists():
        subprocess.run(["cargo", "build", "--bin", "neuropilot"], cwd=REPO, check=True)
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server():
    addr = f"127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [str(binary()), "serve", "--listen", addr],
        env={**os.environ, "RUST_LOG": os.environ.get("RUST_LOG", "info")},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    channel = grpc.insecure_channel(addr)
    try:
        grpc.channel_ready_future(channel).result(timeout=60)
    except grpc.FutureTimeoutError:
        proc.kill()
        out, _ = proc.communicate()
        pytest.fail(f"neuropilot serve did not come up on {addr}:\n{out}")
    yield addr, proc
    channel.close()
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)


def test_example_drives_rotation_plant_corner_to_corner(server, tmp_path, capsys):
    addr, _ = server
    out = tmp_path / "rotation_path.png"
    rc = example_drive.main(["--addr", addr, "--out", str(out)])
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0 and summary["reached"], summary
    assert summary["final_distance"] < 1.0 / 64
    assert out.exists() and out.stat().st_size > 1000


def test_error_codes(server):
    addr, _ = server
    with grpc.insecure_channel(addr) as ch:
        stub = pb2_grpc.ControllerStub(ch)
        with pytest.raises(grpc.RpcError) as e:
            stub.GetSession(pb2.SessionRef(session_id="nope"))
        assert e.value.code() == grpc.StatusCode.NOT_FOUND
        with pytest.raises(grpc.RpcError) as e:
            stub.CreateSession(pb2.CreateSessionRequest())
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "world" in e.value.details()
        wall = pb2.Obstacle(box=pb2.Box(lower=[0.45, -0.1], upper=[0.55, 1.1]))
        info = stub.CreateSession(
            pb2.CreateSessionRequest(
                world=pb2.WorldSpec(lower=[0, 0], upper=[1, 1], cells=[16, 16], obstacles=[wall]),
                plant=pb2.PlantSpec(linear=pb2.LinearPlant()),
            )
        )
        with pytest.raises(grpc.RpcError) as e:
            list(stub.Drive(pb2.DriveRequest(session_id=info.session_id, start=[0.9, 0.9], target=[0.1, 0.1])))
        assert e.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        steps = list(stub.Drive(pb2.DriveRequest(session_id=info.session_id, start=[0.9, 0.9], target=[0.7, 0.1])))
        assert steps[-1].reply.reached
        stub.CloseSession(pb2.SessionRef(session_id=info.session_id))


def test_moving_ai_map_scenarios_are_reached_through_stream_control(server):
    """world_from_movingai at the map's resolution (cells left to the server), a holonomic plant,
    the client's own Euler steps: every sampled scenario reached, no step into a blocked cell."""
    import queue

    from neuropilot_client import world_from_movingai
    from neuropilot_client.maps import read_movingai

    addr, _ = server
    maps = REPO / "tests" / "data" / "maps"
    width, height, blocked = read_movingai(maps / "room-32-32-4.map")
    lines = (maps / "room-32-32-4-random-1.scen").read_text().splitlines()[1:]
    picked = [lines[k * len(lines) // 6].split("\t") for k in range(6)]
    with grpc.insecure_channel(addr) as ch:
        stub = pb2_grpc.ControllerStub(ch)
        info = stub.CreateSession(pb2.CreateSessionRequest(
            world=world_from_movingai(maps / "room-32-32-4.map"),
            plant=pb2.PlantSpec(linear=pb2.LinearPlant(controls=2, f=[1, 0, 0, 1])),
            controller=pb2.ControllerSpec(speed=4, tolerance=0.5)))
        assert list(info.cells) == [width, height] and info.field == "descent"
        for f in picked:
            start = [int(f[4]) + 0.5, int(f[5]) + 0.5]
            goal = [int(f[6]) + 0.5, int(f[7]) + 0.5]
            outbox: queue.Queue = queue.Queue()
            outbox.put(pb2.ControlRequest(session_id=info.session_id, seq=0, state=start, target=goal))
            q, reached = start, False
            replies = stub.StreamControl(iter(outbox.get, None))
            for seq, reply in enumerate(replies, start=1):
                if reply.reached or reply.stalled or seq > 2000:
                    reached = reply.reached
                    outbox.put(None)
                    break
                nxt = [q[i] + 0.1 * reply.control[i] for i in range(2)]
                for t in (0.25, 0.5, 0.75, 1.0):
                    x, y = (q[i] + t * (nxt[i] - q[i]) for i in range(2))
                    assert not blocked[int(y) * width + int(x)], (f, x, y)
                q = nxt
                outbox.put(pb2.ControlRequest(seq=seq, state=q))
            assert reached, f
        stub.CloseSession(pb2.SessionRef(session_id=info.session_id))


def test_ros_map_becomes_a_world_with_unknown_cells_blocked(tmp_path):
    from neuropilot_client import world_from_ros

    pgm = b"P5\n# c\n3 2\n255\n" + bytes([0, 254, 254, 254, 254, 205])
    (tmp_path / "m.pgm").write_bytes(pgm)
    (tmp_path / "m.yaml").write_text(
        "image: m.pgm\nresolution: 0.5\norigin: [-1.0, 2.0, 0.0]\nnegate: 0\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\n")
    w = world_from_ros(tmp_path / "m.yaml")
    assert list(w.lower) == [-1.0, 2.0] and list(w.upper) == [0.5, 3.0]
    assert list(w.occupancy.shape) == [3, 2] and not w.cells
    # bottom row (y = 0) is the image's last row: free, free, unknown; the top row: occupied, free, free
    assert list(w.occupancy.occupied) == [0, 0, 1, 1, 0, 0]


def test_sigterm_shuts_down_gracefully(server):
    _, proc = server
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0, out
    assert "server stopped" in out


def test_config_file_sets_limits(tmp_path):
    cfg = tmp_path / "serve.toml"
    cfg.write_text("[limits]\nmax_sessions = 1\n")
    addr = f"127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [str(binary()), "serve", "--listen", addr, "--config", str(cfg)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        with grpc.insecure_channel(addr) as ch:
            grpc.channel_ready_future(ch).result(timeout=60)
            stub = pb2_grpc.ControllerStub(ch)
            req = pb2.CreateSessionRequest(
                world=pb2.WorldSpec(lower=[0, 0], upper=[1, 1], cells=[8, 8]),
                plant=pb2.PlantSpec(linear=pb2.LinearPlant()),
            )
            stub.CreateSession(req)
            with pytest.raises(grpc.RpcError) as e:
                stub.CreateSession(req)
            assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=30)
    assert proc.returncode == 0

    bad = tmp_path / "bad.toml"
    bad.write_text("[limits]\nno_such_key = 1\n")
    out = subprocess.run(
        [str(binary()), "serve", "--listen", f"127.0.0.1:{free_port()}", "--config", str(bad)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode != 0 and "no_such_key" in out.stderr


def test_learn_saves_weights_and_a_learned_session_drives_a_plant_process(tmp_path):
    """Learn (streamed progress, save_as into --weights DIR), numpy reads the file, a LEARNED
    session drives a shared-memory plant process (Drive.shm_plant) to the target."""
    from safetensors.numpy import load_file

    weights = tmp_path / "weights"
    weights.mkdir()
    addr = f"127.0.0.1:{free_port()}"
    server = subprocess.Popen(
        [str(binary()), "serve", "--listen", addr, "--weights", str(weights)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    name = f"py-{os.getpid()}"
    plant = subprocess.Popen(
        [str(binary()), "plant", "--name", name, "--model", "rotation",
         "--start", "0.9,0.9", "--dt", "0.01", "--exit-when-reached"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        with grpc.insecure_channel(addr) as ch:
            grpc.channel_ready_future(ch).result(timeout=60)
            stub = pb2_grpc.ControllerStub(ch)
            world = pb2.WorldSpec(lower=[0, 0], upper=[1, 1], cells=[12, 12])
            rotation = pb2.PlantSpec(rotation=pb2.RotationPlant(alpha_max=1.5707963267948966))
            info = stub.CreateSession(pb2.CreateSessionRequest(world=world, plant=rotation))
            progress = list(stub.Learn(pb2.LearnRequest(
                session_id=info.session_id, samples=2000, seed=1, save_as="py", report_every=500)))
            assert [p.samples_done for p in progress] == [500, 1000, 1500, 2000, 2000]
            assert progress[-1].done and progress[-1].saved_as == "py"
            assert progress[-1].error_mean < progress[0].error_mean
            tensors = load_file(str(weights / "py.safetensors"))
            ids = 12 * 12 * 4  # connection ids: neurons x neighbours per neuron (2n)
            assert tensors["commands"].shape == (ids, 4)
            learned = stub.CreateSession(pb2.CreateSessionRequest(
                world=world, plant=rotation,
                controller=pb2.ControllerSpec(commands=pb2.LEARNED, weights="py")))
            assert learned.commands == "learned:py"
            steps = list(stub.Drive(pb2.DriveRequest(
                session_id=learned.session_id, target=[0.1, 0.1], shm_plant=name)))
            assert steps[-1].reply.reached, steps[-1]
        out, _ = plant.communicate(timeout=30)
        assert json.loads(out.strip().splitlines()[-1])["exit"] == "reached"
    finally:
        for p in (plant, server):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                p.communicate(timeout=30)
