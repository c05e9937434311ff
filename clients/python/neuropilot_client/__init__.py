"""Python client of the neuropilot gRPC service (package ``neuropilot.v1``).

    from neuropilot_client import Client, pb2

    with Client("127.0.0.1:50051") as client:
        info = client.create_session(world, plant)
        run = client.drive(info.session_id, start, target, plant_step, dt=0.01, max_steps=5000)
        client.close(info.session_id)

The generated stubs ship inside the package (``neuropilot_client._proto``), made from
``proto/neuropilot/v1/controller.proto`` by ``generate_stubs.py`` of the repository; importing
the package needs grpcio and protobuf, not grpcio-tools. ``ShmPlant`` (a plant simulator served
over shared memory) needs the ``sim`` extra, imported only when a plant starts.
"""

from __future__ import annotations

from ._proto.neuropilot.v1 import controller_pb2 as pb2
from ._proto.neuropilot.v1 import controller_pb2_grpc as pb2_grpc
from .client import Client, DriveResult
from .maps import world_from_movingai, world_from_ros
from .plants import RotationPlant
from .shm import ShmPlant

__all__ = [
    "Client",
    "DriveResult",
    "RotationPlant",
    "ShmPlant",
    "pb2",
    "pb2_grpc",
    "stubs",
    "world_from_movingai",
    "world_from_ros",
]


def stubs():
    """Returns ``(controller_pb2, controller_pb2_grpc)``, the generated modules."""
    return pb2, pb2_grpc
