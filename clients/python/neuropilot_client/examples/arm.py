"""The MuJoCo arm of the physics-plant example: a planar arm of three hinge joints, velocity
servos on coupled tendons, two posts in its workspace (``arm3.xml``).

What the service is told is only the joint box and a lattice of blocked cells; the gains and the
coupling of the actuators stay here. Everything uses MuJoCo's own kinematics and collision
detection; nothing here knows how the service plans.
"""

from __future__ import annotations

import math
from importlib import resources
from typing import Optional, Sequence

import numpy as np

#: Link lengths (m) and capsule radius of the arm (as in ``arm3.xml``).
LINKS = (0.40, 0.32, 0.24)
RADIUS = 0.02
#: The joint box the service plans in (rad); the joint limits lie 0.05 rad beyond it.
BOX_LOWER = (-2.7, -2.5, -2.5)
BOX_UPPER = (2.7, 2.5, 2.5)
#: Tendon coefficients of the three velocity servos (rows): servo k's length is
#: ``COUPLING[k] · q``, its force ``KV[k] (u_k − COUPLING[k] · q̇)``. The steady joint velocity
#: is ``inv(COUPLING) u``.
COUPLING = (
    (0.3784, -0.0622, -0.1659),
    (-0.0778, 0.3142, 0.1711),
    (0.1452, -0.1198, 0.3473),
)
#: Velocity-servo gains (N m s / rad per tendon unit): high enough that the joint velocities
#: settle within about 10 ms, well inside one babbling movement.
KV = (1500.0, 1500.0, 1500.0)
ARM_GEOMS = ("link1", "link2", "link3")
OBSTACLE_GEOMS = ("post1", "post2")


def model_xml() -> str:
    """The arm's MJCF with the coupling and gains filled in."""
    xml = resources.files(__package__).joinpath("arm3.xml").read_text()
    for i in range(3):
        for j in range(3):
            xml = xml.replace(f"C{i + 1}{j + 1}", repr(COUPLING[i][j]))
        xml = xml.replace(f"KV{i + 1}", repr(KV[i]))
    return xml


def steady_gain() -> np.ndarray:
    """The matrix from commands to steady joint velocities the design intends, ``inv(C)``."""
    return np.linalg.inv(np.array(COUPLING))


class Arm:
    """One simulation of the arm. ``step`` and ``reset`` have the ``ShmPlant`` signatures.

    ``step(q, u, dt)`` writes ``u`` to the actuators unchanged and advances ``dt`` (``substeps``
    MuJoCo steps of ``timestep``); after every ``mj_step`` it counts whether an arm link touches a
    post (``contact_steps``)."""

    def __init__(self, substeps: int = 5, timestep: float = 0.002):
        import mujoco  # noqa: PLC0415 (the sim extra)

        self.mj = mujoco
        self.model = mujoco.MjModel.from_xml_string(model_xml())
        self.model.opt.timestep = timestep
        self.data = mujoco.MjData(self.model)
        self.substeps = substeps
        self.dt = substeps * timestep
        gid = lambda n: mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
        self.arm_ids = [gid(n) for n in ARM_GEOMS]
        self.obstacle_ids = [gid(n) for n in OBSTACLE_GEOMS]
        self._obstacles = set(self.obstacle_ids)
        self._arm = set(self.arm_ids)
        self.contact_steps = 0
        self.mj_steps = 0
        # a second model for geometry queries, so that they never disturb the simulation
        self._probe_model = mujoco.MjModel.from_xml_string(model_xml())
        self._probe = mujoco.MjData(self._probe_model)

    # -- the plant ---------------------------------------------------------------------------

    def reset(self, q: Sequence[float]) -> list:
        """Places the arm at joint angles ``q`` at rest."""
        d = self.data
        self.mj.mj_resetData(self.model, d)
        d.qpos[:] = q
        d.qvel[:] = 0.0
        d.ctrl[:] = 0.0
        self.mj.mj_forward(self.model, d)
        return d.qpos.tolist()

    def step(self, q: Sequence[float], u: Sequence[float], dt: float) -> list:  # noqa: ARG002
        """Applies ``u`` to the servos for ``dt`` (a multiple of the timestep) and returns the
        joint angles. The simulation's own state is the truth; ``q`` is what the protocol last
        published, which it equals."""
        d = self.data
        d.ctrl[:] = u
        for _ in range(self.substeps):
            self.mj.mj_step(self.model, d)
            self.mj_steps += 1
            if self._touching(d):
                self.contact_steps += 1
        return d.qpos.tolist()

    def _touching(self, d) -> bool:
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = c.geom1, c.geom2
            if ((g1 in self._arm and g2 in self._obstacles) or (g2 in self._arm and g1 in self._obstacles)) and (
                c.dist < 0.0
            ):
                return True
        return False

    # -- geometry ----------------------------------------------------------------------------

    def touches(self, q: Sequence[float], margins: Optional[Sequence[float]] = None) -> bool:
        """True when the arm at ``q`` touches a post, or comes closer than ``margins[k]`` to one
        with link k: MuJoCo's signed distance between the geoms (``mj_geomDistance``, its
        collision machinery) after forward kinematics."""
        m, d = self._probe_model, self._probe
        margins = margins or (0.0, 0.0, 0.0)
        d.qpos[:] = q
        self.mj.mj_kinematics(m, d)
        for gid, mg in zip(self.arm_ids, margins):
            for ob in self.obstacle_ids:
                # distmax bounds the search: anything farther than the margin is "far"
                if self.mj.mj_geomDistance(m, d, gid, ob, mg + 0.01, None) < mg:
                    return True
        return False

    def link_points(self, q: Sequence[float]) -> np.ndarray:
        """The base, the joints and the tip in the plane (4 × 2), by forward kinematics."""
        pts = [(0.0, 0.0)]
        a = 0.0
        x = y = 0.0
        for qi, length in zip(q, LINKS):
            a += qi
            x += length * math.cos(a)
            y += length * math.sin(a)
            pts.append((x, y))
        return np.array(pts)

    def obstacles(self) -> list:
        """The posts as (x, y, radius)."""
        return [
            (float(self.model.geom_pos[g][0]), float(self.model.geom_pos[g][1]), float(self.model.geom_size[g][0]))
            for g in self.obstacle_ids
        ]


def cell_margins(cells: Sequence[int]) -> list:
    """The clearance each link keeps at a cell centre so that nothing within the cell touches a
    post: a joint turned by at most half a cell moves a point of link k by at most that angle
    times its distance from the joint, so link k keeps ``Σ_{j ≤ k} (w_j / 2) · R_jk``, R_jk the
    farthest point of link k from joint j (its capsule radius included)."""
    half = [(BOX_UPPER[a] - BOX_LOWER[a]) / cells[a] / 2 for a in range(3)]
    out = []
    for k in range(3):
        out.append(sum(half[j] * (sum(LINKS[j : k + 1]) + RADIUS) for j in range(k + 1)))
    return out


def centres(cells: Sequence[int]) -> list:
    """Cell centres per axis."""
    return [
        [BOX_LOWER[a] + (i + 0.5) * (BOX_UPPER[a] - BOX_LOWER[a]) / cells[a] for i in range(cells[a])]
        for a in range(3)
    ]


def occupancy(arm: Arm, cells: Sequence[int], margins: Optional[Sequence[float]] = None) -> np.ndarray:
    """Blocked cells of the joint lattice: a cell is blocked where the arm at its centre
    configuration touches a post with the clearance ``margins`` (default :func:`cell_margins`).
    Indexed ``[i0, i1, i2]``; the wire order (axis 0 fastest) is ``blocked.ravel(order="F")``."""
    margins = cell_margins(cells) if margins is None else margins
    c = centres(cells)
    blocked = np.zeros(tuple(cells), dtype=bool)
    for i in range(cells[0]):
        for j in range(cells[1]):
            for k in range(cells[2]):
                blocked[i, j, k] = arm.touches((c[0][i], c[1][j], c[2][k]), margins)
    return blocked


def cell_of(q: Sequence[float], cells: Sequence[int]) -> tuple:
    """The lattice cell holding ``q``."""
    out = []
    for a in range(3):
        w = (BOX_UPPER[a] - BOX_LOWER[a]) / cells[a]
        out.append(min(cells[a] - 1, max(0, int((q[a] - BOX_LOWER[a]) // w))))
    return tuple(out)


def component(blocked: np.ndarray, seed_cell: tuple) -> np.ndarray:
    """The free cells face-connected to ``seed_cell`` (a face step never cuts a corner, so any
    of the service's connectivity rules joins them)."""
    comp = np.zeros(blocked.shape, dtype=bool)
    if blocked[seed_cell]:
        return comp
    stack = [seed_cell]
    comp[seed_cell] = True
    shape = blocked.shape
    while stack:
        c = stack.pop()
        for a in range(3):
            for s in (-1, 1):
                n = list(c)
                n[a] += s
                if 0 <= n[a] < shape[a]:
                    n = tuple(n)
                    if not comp[n] and not blocked[n]:
                        comp[n] = True
                        stack.append(n)
    return comp


def segment_touches(arm: Arm, a: Sequence[float], b: Sequence[float], step: float = 0.01) -> bool:
    """True when the straight joint-space segment from ``a`` to ``b`` makes the arm touch a post
    (checked every ``step`` rad along it, and at both ends)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    k = max(1, int(math.ceil(np.max(np.abs(b - a)) / step)))
    return any(arm.touches(a + (b - a) * t / k) for t in range(k + 1))


def random_in(rng: np.random.Generator, mask: np.ndarray, cells: Sequence[int]) -> list:
    """A configuration uniform over the cells of ``mask``: a random cell, then a uniform point in
    it (every cell has the same volume)."""
    idx = np.argwhere(mask)
    i = idx[rng.integers(len(idx))]
    return [
        BOX_LOWER[a] + (i[a] + rng.uniform(0.0, 1.0)) * (BOX_UPPER[a] - BOX_LOWER[a]) / cells[a] for a in range(3)
    ]
