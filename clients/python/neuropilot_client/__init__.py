"""Python client of the neuropilot gRPC service (package ``neuropilot.v1``).

The stubs are generated from ``proto/neuropilot/v1/controller.proto`` of this repository with
grpcio-tools, into ``neuropilot_client/gen/`` (at install time by ``run_tests.sh`` /
``python -m neuropilot_client.generate``, or lazily on first import when missing or stale).
"""

from __future__ import annotations

import importlib
import math
import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
GEN = HERE / "gen"
PROTO_ROOT = Path(os.environ.get("NEUROPILOT_PROTO_ROOT", HERE.parent.parent.parent / "proto"))
PROTO = PROTO_ROOT / "neuropilot" / "v1" / "controller.proto"


def generate(force: bool = False) -> Path:
    """Generates the Python stubs from the proto file into ``gen/`` (when missing or stale)."""
    out = GEN / "neuropilot" / "v1" / "controller_pb2.py"
    if not force and out.exists() and out.stat().st_mtime >= PROTO.stat().st_mtime:
        return GEN
    from grpc_tools import protoc  # grpcio-tools
    import grpc_tools

    GEN.mkdir(parents=True, exist_ok=True)
    include = Path(grpc_tools.__file__).resolve().parent / "_proto"
    rc = protoc.main(
        [
            "grpc_tools.protoc",
            f"-I{PROTO_ROOT}",
            f"-I{include}",
            f"--python_out={GEN}",
            f"--grpc_python_out={GEN}",
            str(PROTO.relative_to(PROTO_ROOT)),
        ]
    )
    if rc != 0:
        raise RuntimeError(f"grpc_tools.protoc failed on {PROTO} (exit {rc})")
    for d in (GEN / "neuropilot", GEN / "neuropilot" / "v1"):
        (d / "__init__.py").touch()
    return GEN


def stubs():
    """Returns ``(controller_pb2, controller_pb2_grpc)``, generating them first if needed."""
    generate()
    if str(GEN) not in sys.path:
        sys.path.insert(0, str(GEN))
    pb2 = importlib.import_module("neuropilot.v1.controller_pb2")
    pb2_grpc = importlib.import_module("neuropilot.v1.controller_pb2_grpc")
    return pb2, pb2_grpc


class RotationPlant:
    """The paper's nonlinear plant (Eq. 17): q' = R(alpha(q)) f0 u on the unit square."""

    def __init__(self, alpha_max: float = math.pi / 2):
        self.alpha_max = alpha_max

    def alpha(self, q):
        d = math.hypot(q[0] - 0.5, q[1] - 0.5)
        return 2.0 * self.alpha_max * (0.5 - d) if d < 0.5 else 0.0

    def velocity(self, q, u):
        x, y = u[0] - u[2], u[1] - u[3]  # f0 u
        a = self.alpha(q)
        c, s = math.cos(a), math.sin(a)
        return [c * x - s * y, s * x + c * y]

    def rk4(self, q, u, dt):
        """One classical RK4 step with the control held constant."""
        k1 = self.velocity(q, u)
        k2 = self.velocity([q[i] + 0.5 * dt * k1[i] for i in range(2)], u)
        k3 = self.velocity([q[i] + 0.5 * dt * k2[i] for i in range(2)], u)
        k4 = self.velocity([q[i] + dt * k3[i] for i in range(2)], u)
        return [q[i] + dt / 6.0 * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i]) for i in range(2)]


from .maps import world_from_movingai, world_from_ros  # noqa: E402,F401
