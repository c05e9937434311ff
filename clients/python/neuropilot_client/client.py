"""``Client``: a channel to a neuropilot server, session helpers and the closed loop."""

from __future__ import annotations

import collections
import os
import queue
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Optional, Sequence, Union

import grpc

from ._proto.neuropilot.v1 import controller_pb2 as pb2
from ._proto.neuropilot.v1 import controller_pb2_grpc as pb2_grpc

PlantStep = Callable[[list, list, float], Sequence[float]]


class _CallDetails(
    collections.namedtuple(
        "_CallDetails", ("method", "timeout", "metadata", "credentials", "wait_for_ready", "compression")
    ),
    grpc.ClientCallDetails,
):
    pass


class _MetadataInterceptor(
    grpc.UnaryUnaryClientInterceptor,
    grpc.UnaryStreamClientInterceptor,
    grpc.StreamUnaryClientInterceptor,
    grpc.StreamStreamClientInterceptor,
):
    """Adds fixed metadata (the bearer token) to every call, of every kind."""

    def __init__(self, metadata: Sequence[tuple[str, str]]):
        self._metadata = tuple(metadata)

    def _details(self, d: grpc.ClientCallDetails) -> _CallDetails:
        return _CallDetails(
            d.method,
            d.timeout,
            tuple(d.metadata or ()) + self._metadata,
            d.credentials,
            getattr(d, "wait_for_ready", None),
            getattr(d, "compression", None),
        )

    def intercept_unary_unary(self, continuation, details, request):
        return continuation(self._details(details), request)

    def intercept_unary_stream(self, continuation, details, request):
        return continuation(self._details(details), request)

    def intercept_stream_unary(self, continuation, details, request_iterator):
        return continuation(self._details(details), request_iterator)

    def intercept_stream_stream(self, continuation, details, request_iterator):
        return continuation(self._details(details), request_iterator)


@dataclass
class DriveResult:
    """A closed loop's record: ``replies[i]`` answers ``states[i]``; ``states[0]`` is the start."""

    states: list = field(default_factory=list)
    replies: list = field(default_factory=list)
    reached: bool = False
    stalled: bool = False

    @property
    def steps(self) -> int:
        """Plant steps taken (``plant_step`` calls)."""
        return len(self.states) - 1

    @property
    def final_state(self) -> list:
        return self.states[-1]

    @property
    def final_distance(self) -> Optional[float]:
        """The server's distance to the target at the last state."""
        return self.replies[-1].distance_to_target if self.replies else None


class Client:
    """A channel to a neuropilot server at ``address`` (``host:port``).

    ``root_cert`` (a PEM file path or the PEM bytes) makes it a TLS channel that trusts that root;
    without it the channel is plaintext. ``token`` is sent with every call as the metadata
    ``authorization: Bearer TOKEN``. ``options`` are gRPC channel options, e.g.
    ``[("grpc.ssl_target_name_override", "localhost")]``. ``stub`` is the generated
    ``ControllerStub`` on the channel, for every RPC without a helper here. Use it as a context
    manager, or call ``close()``, to close the channel.
    """

    def __init__(
        self,
        address: str,
        token: Optional[str] = None,
        root_cert: Union[str, os.PathLike, bytes, None] = None,
        *,
        options: Optional[Sequence[tuple[str, Any]]] = None,
    ):
        self.address = address
        if root_cert is not None:
            pem = bytes(root_cert) if isinstance(root_cert, (bytes, bytearray)) else Path(root_cert).read_bytes()
            credentials = grpc.ssl_channel_credentials(root_certificates=pem)
            self._channel = grpc.secure_channel(address, credentials, options=options)
        else:
            self._channel = grpc.insecure_channel(address, options=options)
        self.channel: grpc.Channel = self._channel
        if token:
            interceptor = _MetadataInterceptor([("authorization", f"Bearer {token}")])
            self.channel = grpc.intercept_channel(self._channel, interceptor)
        self.stub = pb2_grpc.ControllerStub(self.channel)

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def wait_ready(self, timeout: Optional[float] = 30.0) -> "Client":
        """Blocks until the channel is connected (``grpc.FutureTimeoutError`` after ``timeout``)."""
        grpc.channel_ready_future(self._channel).result(timeout=timeout)
        return self

    def create_session(self, world, plant, controller=None, *, timeout: Optional[float] = None):
        """``CreateSession`` with the given ``WorldSpec``, ``PlantSpec`` and optional
        ``ControllerSpec``; returns the ``SessionInfo``."""
        request = pb2.CreateSessionRequest(world=world, plant=plant)
        if controller is not None:
            request.controller.CopyFrom(controller)
        return self.stub.CreateSession(request, timeout=timeout)

    def close(self, session_id: Optional[str] = None, *, timeout: Optional[float] = None):
        """With a session id: ``CloseSession``, returning the session's last ``SessionInfo``.
        Without: closes the channel."""
        if session_id is None:
            self._channel.close()
            return None
        return self.stub.CloseSession(pb2.SessionRef(session_id=session_id), timeout=timeout)

    def drive(
        self,
        session_id: str,
        start: Sequence[float],
        target: Sequence[float],
        plant_step: PlantStep,
        dt: float,
        max_steps: int,
        *,
        send_time: bool = False,
        timeout: Optional[float] = None,
    ) -> DriveResult:
        """The closed loop over ``StreamControl``: sends the state, gets the ``ControlReply``,
        computes the next state with ``plant_step(state, control, dt)`` and sends it, until a
        reply says ``reached`` or ``stalled`` or ``max_steps`` plant steps are taken. One request
        per reply, in order; the first request carries the session and the target. With
        ``send_time`` each request carries its time (``seq * dt``), which online adaptation
        (``ControllerSpec.adapt``) learns from. Server errors raise ``grpc.RpcError``."""
        run = DriveResult(states=[[float(x) for x in start]])
        outbox: queue.Queue = queue.Queue()

        def requests() -> Iterator[Any]:
            while True:
                request = outbox.get()
                if request is None:
                    return
                yield request

        def request(seq: int, state: list, **first) -> Any:
            if send_time:
                first["time"] = seq * dt
            return pb2.ControlRequest(seq=seq, state=state, **first)

        outbox.put(request(0, run.states[0], session_id=session_id, target=[float(x) for x in target]))
        call = self.stub.StreamControl(requests(), timeout=timeout)
        try:
            for reply in call:
                if reply.seq != len(run.replies):
                    raise RuntimeError(f"reply to seq {reply.seq}, expected {len(run.replies)}")
                run.replies.append(reply)
                if reply.reached:
                    run.reached = True
                    break
                if reply.stalled:
                    run.stalled = True
                    break
                if run.steps >= max_steps:
                    break
                state = [float(x) for x in plant_step(run.states[-1], list(reply.control), dt)]
                run.states.append(state)
                outbox.put(request(run.steps, state))
            else:
                raise RuntimeError("the server ended the control stream early")
        finally:
            outbox.put(None)
            call.cancel()
        return run

    def learn(self, session_id: str, samples: int, *, timeout: Optional[float] = None, **options) -> Iterator[Any]:
        """``Learn`` with ``LearnRequest(session_id, samples, **options)`` (``seed``, ``save_as``,
        ``overwrite``, ``report_every``, ``schedule``, ...): yields each ``LearnProgress``; the last has
        ``done = True``. Closing the iterator early cancels the call (the server keeps the
        weights learned so far)."""
        request = pb2.LearnRequest(session_id=session_id, samples=samples, **options)
        return self._stream(self.stub.Learn, request, timeout)

    @staticmethod
    def _stream(rpc, request, timeout) -> Iterator[Any]:
        call = rpc(request, timeout=timeout)
        try:
            yield from call
        finally:
            call.cancel()
