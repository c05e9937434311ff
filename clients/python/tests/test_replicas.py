"""Two real ``neuropilot serve`` replicas sharing a weights directory, and a ``Client`` of both:
the replica serving a drive is stopped after it has answered ticks (SIGKILL, then SIGTERM, which
drains), and the drive still reaches its target on the other replica, carrying on from its last
state; a learned session created again elsewhere loads its commands from the shared directory."""

from __future__ import annotations

import math
import signal
import socket
import subprocess

import grpc
import pytest

from neuropilot_client import Client, RotationPlant, stubs

pb2, _ = stubs()

WORLD = pb2.WorldSpec(lower=[0, 0], upper=[1, 1], cells=[16, 16])
ROTATION = pb2.PlantSpec(rotation=pb2.RotationPlant(alpha_max=math.pi / 2))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def replicas(neuropilot_bin, tmp_path):
    """Two servers on free ports with one weights directory and a 3 s shutdown grace: a list of
    ``(address, process)``."""
    weights = tmp_path / "weights"
    weights.mkdir()
    config = tmp_path / "serve.toml"
    config.write_text("[runtime]\nshutdown_grace_ms = 3000\n")
    started = []
    for k in range(2):
        addr = f"127.0.0.1:{_free_port()}"
        log = open(tmp_path / f"serve-{k}.log", "w")
        proc = subprocess.Popen(
            [str(neuropilot_bin), "serve", "--listen", addr, "--weights", str(weights), "--config", str(config)],
            stdout=log, stderr=log)
        log.close()
        started.append((addr, proc))
    for addr, _ in started:
        with Client(addr) as c:
            c.wait_ready(timeout=60)
    yield started
    for _, proc in started:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)


def home_of(replicas, session_id: str) -> int:
    """The index of the replica that has ``session_id``."""
    for i, (addr, _) in enumerate(replicas):
        with Client(addr) as c:
            try:
                c.stub.GetSession(pb2.SessionRef(session_id=session_id), timeout=10)
                return i
            except grpc.RpcError:
                pass
    raise AssertionError(f"no replica has session {session_id}")


def drive_through_a_stop(replicas, sig, controller=None):
    addresses = [a for a, _ in replicas]
    with Client(addresses) as client:
        client.wait_ready(timeout=30)
        info = client.create_session(WORLD, ROTATION, controller)
        home = home_of(replicas, info.session_id)
        plant = RotationPlant(math.pi / 2)
        steps = 0

        def step(q, u, dt):
            nonlocal steps
            steps += 1
            if steps == 5:  # the home replica has answered five ticks
                replicas[home][1].send_signal(sig)
            return plant.rk4(q, u, dt)

        run = client.drive(info.session_id, [0.9, 0.9], [0.1, 0.1], step, 0.01, 5000, timeout=120)
        assert run.reached, (run.steps, run.final_distance)
        assert run.failovers >= 1
        # carried on from the last state: no step of the path jumps back to the start
        jumps = [math.dist(a, b) for a, b in zip(run.states, run.states[1:])]
        assert max(jumps) < 0.05, max(jumps)
        # the replies' seqs run on without a gap or a repeat across the move
        assert [r.seq for r in run.replies] == list(range(len(run.replies)))
        # the client follows the session: GetSession and CloseSession find it on the other replica
        moved = client.get_session(info.session_id, timeout=10)
        assert moved.session_id != info.session_id
        assert home_of(replicas, moved.session_id) != home
        client.close(info.session_id, timeout=10)
    return run


def test_a_drive_moves_to_another_replica_when_its_replica_is_killed(replicas):
    drive_through_a_stop(replicas, signal.SIGKILL)


def test_a_learned_session_moves_to_another_replica_when_its_replica_drains(replicas):
    # weights saved into the shared directory by one replica
    with Client(replicas[0][0]) as one:
        s = one.create_session(WORLD, ROTATION)
        progress = list(one.learn(s.session_id, 1500, seed=2, save_as="shared", timeout=120))
        assert progress[-1].saved_as == "shared"
    learned = pb2.ControllerSpec(commands=pb2.LEARNED, weights="shared")
    # both replicas load them, and give the same controls at one state
    controls = []
    for addr, _ in replicas:
        with Client(addr) as c:
            info = c.create_session(WORLD, ROTATION, learned)
            assert info.commands == "learned:shared"
            reply = next(iter(c.stub.StreamControl(
                iter([pb2.ControlRequest(session_id=info.session_id, seq=0, state=[0.8, 0.7], target=[0.1, 0.1])]),
                timeout=30)))
            controls.append(list(reply.control))
    assert controls[0] == controls[1]
    run = drive_through_a_stop(replicas, signal.SIGTERM, learned)
    # the replica that was stopped drained: some reply said so before the move
    assert any(r.draining for r in run.replies)


def test_a_fleet_stays_on_one_replica_and_moves_together(replicas, fleet_robot):
    """Two robots of one fleet are made on one replica (the second from the world's spec, which
    the turn between replicas would put on the other); when that replica is killed under one
    robot's drive, the parked robot moves along, so the driving one still keeps clear of it."""
    addresses = [a for a, _ in replicas]
    world, plant, euler = fleet_robot
    fleet = pb2.ControllerSpec(fleet="moving")

    with Client(addresses) as client:
        client.wait_ready(timeout=30)
        parked = client.create_session(world, plant, fleet)
        robot = client.create_session(world, plant, fleet)
        home = home_of(replicas, parked.session_id)
        assert home_of(replicas, robot.session_id) == home
        # another client (another robot's process), its addresses in another order, agrees
        with Client(list(reversed(addresses))) as other:
            other.wait_ready(timeout=30)
            for _ in range(2):
                third = other.create_session(world, plant, fleet)
                assert home_of(replicas, third.session_id) == home
                other.close(third.session_id)
        at = [16.5, 16.7]
        client.drive(parked.session_id, at, [28.5, 28.5], euler, 0.0, 1, timeout=60)
        steps = 0

        def step(q, u, dt):
            nonlocal steps
            steps += 1
            if steps == 5:
                replicas[home][1].send_signal(signal.SIGKILL)
            return euler(q, u, dt)

        run = client.drive(robot.session_id, [4.5, 16.5], [28.5, 16.5], step, 1 / 3, 600, timeout=120)
        assert run.reached, run.final_distance
        assert run.failovers >= 1
        closest = min(math.dist(q, at) for q in run.states)
        assert closest >= 3.0, closest
        moved = [client.get_session(s.session_id, timeout=10).session_id for s in (parked, robot)]
        assert {home_of(replicas, m) for m in moved} == {1 - home}


def test_fleet_keys_and_ranks_agree_with_the_rust_client():
    """The literals are the Rust client's values (tests/service.rs): clients in either language
    put a fleet on one replica and give its sessions one key."""
    from neuropilot_client.client import fleet_key, fleet_rank

    assert fleet_key("warehouse-1") == "fleet-a1a0b54987b8da9df8b6e9db8d95a1a0"
    assert fleet_rank("warehouse-1", "10.0.0.1:50051") == 16301358098069676125
