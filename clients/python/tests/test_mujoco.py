"""The MuJoCo arm of the physics example: its gains and coupling measured on the physics, its
collision geometry, the joint-space world it sends, and a small run of the example command
against a real ``neuropilot serve``."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from neuropilot_client.examples import arm as A


@pytest.fixture(scope="module")
def arm():
    return A.Arm()


def measured_gain(arm, amplitude=0.2, seconds=0.3) -> np.ndarray:
    """Steady joint velocities per unit command, one actuator at a time, on the physics."""
    g = np.zeros((3, 3))
    for k in range(3):
        arm.reset([0.0, 0.0, 0.0])
        u = [0.0, 0.0, 0.0]
        u[k] = amplitude
        for _ in range(round(seconds / arm.dt)):
            arm.step(None, u, arm.dt)
        g[:, k] = arm.data.qvel / amplitude
    return g


def test_servo_gains_are_far_from_one_and_the_joints_are_coupled(arm):
    g = measured_gain(arm)
    diag = np.abs(np.diag(g))
    # each gain at least a factor 2 away from 1
    assert all(d >= 2.0 or d <= 0.5 for d in diag), g
    # every off-diagonal entry at least 0.3 times the diagonal entry of its row
    for i in range(3):
        for j in range(3):
            if i != j:
                assert abs(g[i, j]) >= 0.3 * diag[i], (i, j, g)
    # and it is the design (inv of the tendon coefficients), to the servo's steady error
    np.testing.assert_allclose(g, A.steady_gain(), rtol=0.02, atol=0.01)


def test_the_arm_placed_inside_a_post_touches_it(arm):
    # link 1 and 2 stretched towards post 1 at (0.50, 0.30): the arm passes through it
    q = [math.atan2(0.30, 0.50), 0.0, 0.0]
    assert arm.touches(q)
    arm.reset(q)
    before = arm.contact_steps
    arm.step(q, [0.0, 0.0, 0.0], arm.dt)
    assert arm.contact_steps - before == arm.substeps
    # folded away from both posts: no contact
    far = [math.pi / 2 + 0.3, 0.0, 0.0]
    assert not arm.touches(far)
    arm.reset(far)
    before = arm.contact_steps
    arm.step(far, [0.0, 0.0, 0.0], arm.dt)
    assert arm.contact_steps == before


def test_every_configuration_in_a_free_cell_is_collision_free(arm):
    """The clearance a cell centre keeps covers its whole cell: random configurations anywhere
    in free cells (not their centres) never touch, by MuJoCo's collision detection with no
    margin; and a cell is blocked when its centre touches a post."""
    cells = [16, 16, 16]
    blocked = A.occupancy(arm, cells)
    assert 0.05 < blocked.mean() < 0.8
    rng = np.random.default_rng(5)
    for _ in range(400):
        q = A.random_in(rng, ~blocked, cells)
        assert not arm.touches(q), q
    c = A.centres(cells)
    for idx in np.argwhere(blocked)[:50]:
        assert arm.touches([c[a][idx[a]] for a in range(3)], A.cell_margins(cells))
    # near misses exist: without its clearance some free cell's neighbourhood would touch
    assert A.cell_margins(cells)[2] > A.cell_margins(cells)[0] > 0


def test_most_straight_segments_between_free_configurations_collide(arm):
    cells = [32, 32, 32]
    free = ~A.occupancy(arm, cells)
    rng = np.random.default_rng(2)
    hits = sum(A.segment_touches(arm, A.random_in(rng, free, cells), A.random_in(rng, free, cells)) for _ in range(100))
    assert hits >= 50, hits


def test_the_example_learns_the_arm_and_drives_it_without_contact(neuropilot_bin, tmp_path):
    """The example command, small: fewer samples, five targets, from a scratch directory."""
    out = tmp_path / "out"
    samples = os.environ.get("NEUROPILOT_ARM_SAMPLES", "12000")
    proc = subprocess.run(
        [
            sys.executable, "-m", "neuropilot_client.examples.mujoco_arm",
            "--out", str(out), "--neuropilot", str(neuropilot_bin), "--targets", "5", "--samples", samples,
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=1800,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    s = json.loads((out / "summary.json").read_text())
    for key in ("targets", "reached", "contacts", "straight_blocked_fraction", "lattice", "learn", "prewired",
                "loop_hz", "round_trip_p50_us", "tick_p50_us"):
        assert key in s, key
    assert set(s["learn"]) >= {"samples", "observed_error_first_deg", "observed_error_last_deg", "commands"}
    assert set(s["prewired"]) >= {"reached", "contacts"}
    assert s["targets"] == 5 and s["lattice"] == [32, 32, 32]
    assert s["reached"] >= 4, proc.stdout
    assert s["contacts"] == 0, proc.stdout
    assert s["straight_blocked_fraction"] >= 0.5
    assert s["learn"]["commands"] == "learn-rpc"
    assert s["learn"]["observed_error_last_deg"] < s["learn"]["observed_error_first_deg"]
    assert s["loop_hz"] > 0 and s["round_trip_p50_us"] > 0 and s["tick_p50_us"] > 0
    for picture in ("arm.png", "joint_path.png"):
        assert (out / picture).stat().st_size > 10_000
