"""Runs the installed Python client against a real ``neuropilot serve`` process on a free port.

The package comes from site-packages (``run_tests.sh`` installs it and runs pytest outside the
source tree); ``example_drive.py`` and the repository's map files are found by path.
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import socket
import subprocess
from pathlib import Path

import grpc
import pytest

from neuropilot_client import Client, RotationPlant, stubs

HERE = Path(__file__).resolve().parent
CLIENT = HERE.parent
REPO = CLIENT.parent.parent

pb2, pb2_grpc = stubs()


def load_example():
    """example_drive.py as a module, loaded from its path (its directory stays off sys.path)."""
    spec = importlib.util.spec_from_file_location("example_drive", CLIENT / "example_drive.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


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
    with Client(addr) as client:
        try:
            client.wait_ready(timeout=60)
        except grpc.FutureTimeoutError:
            proc.kill()
            out, _ = proc.communicate()
            pytest.fail(f"neuropilot serve did not come up on {addr}:\n{out}")
    yield addr, proc
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)


def test_example_drives_rotation_plant_corner_to_corner(server, tmp_path, capsys):
    addr, _ = server
    out = tmp_path / "rotation_path.png"
    rc = load_example().main(["--addr", addr, "--out", str(out)])
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0 and summary["reached"], summary
    assert summary["final_distance"] < 1.0 / 64
    assert out.exists() and out.stat().st_size > 1000


def test_error_codes(server):
    addr, _ = server
    with Client(addr) as client:
        stub = client.stub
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


def test_paper_preset_drives_the_rotation_plant_home(server):
    """ControllerSpec.preset: "paper" turns the wall guard and the clearance off; the session says
    so, and the plant still reaches the corner; an unknown preset is INVALID_ARGUMENT."""
    addr, _ = server
    world = pb2.WorldSpec(lower=[0, 0], upper=[1, 1], cells=[16, 16],
                          obstacles=[pb2.Obstacle(ball=pb2.Ball(center=[0.5, 0.5], radius=0.15))])
    plant = pb2.PlantSpec(rotation=pb2.RotationPlant(alpha_max=1.5707963))
    with Client(addr) as client:
        with pytest.raises(grpc.RpcError) as e:
            client.create_session(world, plant, pb2.ControllerSpec(preset="papers"))
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "controller.preset" in e.value.details()
        info = client.create_session(world, plant, pb2.ControllerSpec(preset="paper"))
        assert info.preset == "paper" and info.clearance == 0.0 and info.field == "dipole"
        result = client.drive(info.session_id, [0.9, 0.9], [0.1, 0.1],
                              RotationPlant().rk4, 0.01, 2000)
        assert result.reached, result.final_distance


def test_a_fleet_shares_one_world_named_by_world_ref(server):
    """A fleet sends its map once: the first robot's session names its world, the others pass
    ``world_ref``; all report one ``world_id`` and each drives home on it."""
    addr, _ = server
    world = pb2.WorldSpec(lower=[0, 0], upper=[1, 1], cells=[16, 16],
                          obstacles=[pb2.Obstacle(ball=pb2.Ball(center=[0.5, 0.5], radius=0.15))])
    plant = pb2.PlantSpec(rotation=pb2.RotationPlant(alpha_max=1.5707963))
    with Client(addr) as client:
        with pytest.raises(ValueError):
            client.create_session(plant=plant)
        first = client.create_session(world, plant)
        assert first.world_id and first.world_bytes > 0
        others = [client.create_session(plant=plant, world_ref=first.world_id) for _ in range(3)]
        assert {o.world_id for o in others} == {first.world_id}
        for s, start in zip([first] + others, [[0.9, 0.9], [0.1, 0.9], [0.9, 0.1], [0.8, 0.8]]):
            result = client.drive(s.session_id, start, [0.1, 0.1], RotationPlant().rk4, 0.01, 2000)
            assert result.reached, result.final_distance
        for s in [first] + others:
            client.close(s.session_id)
        with pytest.raises(grpc.RpcError) as e:
            client.create_session(plant=plant, world_ref=first.world_id)
        assert e.value.code() == grpc.StatusCode.NOT_FOUND


def test_fleet_members_avoid_each_other(server, fleet_robot):
    """Two robots of one fleet (``ControllerSpec.fleet``, ``PlantSpec.radius``) on one open map:
    one ticks once where it parks, the other drives past it and keeps the sum of their radii
    clear; a member on another world is FAILED_PRECONDITION."""
    addr, _ = server
    world, plant, euler = fleet_robot
    controller = pb2.ControllerSpec(fleet="py-fleet")

    with Client(addr) as client:
        parked = client.create_session(world, plant, controller)
        robot = client.create_session(plant=plant, controller=controller, world_ref=parked.world_id)
        assert (robot.fleet, robot.radius, robot.world_id) == ("py-fleet", 1.5, parked.world_id)
        at = [16.5, 16.7]
        client.drive(parked.session_id, at, [28.5, 28.5], euler, 0.0, 1)
        result = client.drive(robot.session_id, [4.5, 16.5], [28.5, 16.5], euler, 1 / 3, 600)
        assert result.reached, result.final_distance
        closest = min(((q[0] - at[0]) ** 2 + (q[1] - at[1]) ** 2) ** 0.5 for q in result.states)
        assert closest >= 3.0, closest
        other = pb2.WorldSpec(lower=[0, 0], upper=[32, 32], cells=[16, 16])
        with pytest.raises(grpc.RpcError) as e:
            client.create_session(other, plant, controller)
        assert e.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        for s in (parked, robot):
            client.close(s.session_id)


def test_moving_ai_map_scenarios_are_reached_through_stream_control(server):
    """world_from_movingai at the map's resolution (cells left to the server), a holonomic plant,
    the client's own Euler steps through Client.drive: every sampled scenario reached, no step
    into a blocked cell."""
    from neuropilot_client import world_from_movingai
    from neuropilot_client.maps import read_movingai

    addr, _ = server
    maps = REPO / "tests" / "data" / "maps"
    width, height, blocked = read_movingai(maps / "room-32-32-4.map")
    lines = (maps / "room-32-32-4-random-1.scen").read_text().splitlines()[1:]
    picked = [lines[k * len(lines) // 6].split("\t") for k in range(6)]

    def euler(q, u, dt):
        return [q[i] + dt * u[i] for i in range(2)]

    with Client(addr) as client:
        info = client.create_session(
            world_from_movingai(maps / "room-32-32-4.map"),
            pb2.PlantSpec(linear=pb2.LinearPlant(controls=2, f=[1, 0, 0, 1])),
            pb2.ControllerSpec(speed=4, tolerance=0.5))
        assert list(info.cells) == [width, height] and info.field == "descent"
        for f in picked:
            start = [int(f[4]) + 0.5, int(f[5]) + 0.5]
            goal = [int(f[6]) + 0.5, int(f[7]) + 0.5]
            run = client.drive(info.session_id, start, goal, euler, 0.1, 2000)
            assert len(run.replies) == len(run.states) and run.states[0] == start
            for q, nxt in zip(run.states, run.states[1:]):
                for t in (0.25, 0.5, 0.75, 1.0):
                    x, y = (q[i] + t * (nxt[i] - q[i]) for i in range(2))
                    assert not blocked[int(y) * width + int(x)], (f, x, y)
            assert run.reached and not run.stalled, f
            assert run.final_distance <= 0.5
        closed = client.close(info.session_id)
        assert closed.session_id == info.session_id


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


def test_client_learn_yields_progress_and_done_last(server):
    addr, _ = server
    with Client(addr) as client:
        info = client.create_session(
            pb2.WorldSpec(lower=[0, 0], upper=[1, 1], cells=[8, 8]), pb2.PlantSpec(linear=pb2.LinearPlant()))
        with pytest.raises(ValueError):
            client.learn(info.session_id, 100, no_such_option=1)
        progress = list(client.learn(info.session_id, 400, seed=3, report_every=100))
        assert [p.samples_done for p in progress][:4] == [100, 200, 300, 400]
        assert progress[-1].done and not any(p.done for p in progress[:-1])
        assert progress[-1].samples_done == progress[-1].samples_total == 400
        assert client.stub.GetSession(pb2.SessionRef(session_id=info.session_id)).commands == "learn-rpc"
        assert client.close(info.session_id).session_id == info.session_id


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
        with Client(addr) as client:
            client.wait_ready(timeout=60)
            world = pb2.WorldSpec(lower=[0, 0], upper=[1, 1], cells=[8, 8])
            plant = pb2.PlantSpec(linear=pb2.LinearPlant())
            client.create_session(world, plant)
            with pytest.raises(grpc.RpcError) as e:
                client.create_session(world, plant)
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
        with Client(addr) as client:
            client.wait_ready(timeout=60)
            stub = client.stub
            world = pb2.WorldSpec(lower=[0, 0], upper=[1, 1], cells=[12, 12])
            rotation = pb2.PlantSpec(rotation=pb2.RotationPlant(alpha_max=1.5707963267948966))
            info = client.create_session(world, rotation)
            progress = list(client.learn(info.session_id, 2000, seed=1, save_as="py", report_every=500))
            assert [p.samples_done for p in progress] == [500, 1000, 1500, 2000, 2000]
            assert progress[-1].done and progress[-1].saved_as == "py"
            assert progress[-1].error_mean < progress[0].error_mean
            tensors = load_file(str(weights / "py.safetensors"))
            ids = 12 * 12 * 4  # connection ids: neurons x neighbours per neuron (2n)
            assert tensors["commands"].shape == (ids, 4)
            learned = client.create_session(
                world, rotation, pb2.ControllerSpec(commands=pb2.LEARNED, weights="py"))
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

