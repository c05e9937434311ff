"""``Client``: a channel to a neuropilot server, session helpers and the closed loop."""

from __future__ import annotations

import collections
import concurrent.futures
import os
import queue
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Optional, Sequence, Union

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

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
    """A closed loop's record: ``replies[i]`` answers ``states[i]``; ``states[0]`` is the start.
    ``failovers`` counts the times the session moved to another replica on the way."""

    states: list = field(default_factory=list)
    replies: list = field(default_factory=list)
    reached: bool = False
    stalled: bool = False
    failovers: int = 0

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


class _Replica:
    """One address: its channel (with the token applied), stubs, health."""

    def __init__(self, address, token, root_cert, options):
        self.address = address
        if root_cert is not None:
            pem = bytes(root_cert) if isinstance(root_cert, (bytes, bytearray)) else Path(root_cert).read_bytes()
            credentials = grpc.ssl_channel_credentials(root_certificates=pem)
            self.raw = grpc.secure_channel(address, credentials, options=options)
        else:
            self.raw = grpc.insecure_channel(address, options=options)
        self.channel: grpc.Channel = self.raw
        if token:
            interceptor = _MetadataInterceptor([("authorization", f"Bearer {token}")])
            self.channel = grpc.intercept_channel(self.raw, interceptor)
        self.stub = pb2_grpc.ControllerStub(self.channel)
        self.health = health_pb2_grpc.HealthStub(self.raw)  # health is never behind the token

    def healthy(self, timeout: float = 2.0) -> bool:
        """The replica's health says SERVING for ``neuropilot.v1.Controller`` (a draining or
        unreachable replica is not healthy)."""
        try:
            reply = self.health.Check(health_pb2.HealthCheckRequest(service=CONTROLLER), timeout=timeout)
        except grpc.RpcError:
            return False
        return reply.status == health_pb2.HealthCheckResponse.SERVING


#: The service whose health says whether a replica takes sessions.
CONTROLLER = "neuropilot.v1.Controller"
#: The pause (seconds) before a drive tries again to make its session elsewhere when no replica
#: took it.
_RETRY_PREPARE = 0.2


def _fnv1a(data: bytes) -> int:
    """64-bit FNV-1a: the same in every client, so that clients agree on a fleet's replica."""
    h = 0xCBF29CE484222325
    for b in data:
        h = ((h ^ b) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h


def fleet_key(fleet: str) -> str:
    """The ``x-session-id`` of every session of ``fleet``: one key for the whole fleet, so that a
    proxy hashing on it routes the fleet to one replica (the clients agree on it: it depends on
    the name alone)."""
    name = fleet.encode()
    return "fleet-%016x%016x" % (_fnv1a(b"key-a:" + name), _fnv1a(b"key-b:" + name))


def fleet_rank(fleet: str, address: str) -> int:
    """Where ``fleet`` goes among replicas: the one of highest rank that serves (rendezvous
    hashing), so that clients with the same addresses put a fleet on the same replica, and move
    it to the same next one."""
    return _fnv1a(fleet.encode() + b"\0" + address.encode())


def _key(key: str):
    """The metadata naming a session for a proxy's affinity."""
    return (("x-session-id", key),)


@dataclass
class _Session:
    """What the client remembers of a session it created: how to make it again, and where it
    lives now."""

    request: Any  # the CreateSessionRequest, with the last world sent for it
    replica: int
    server_id: str
    # its x-session-id: made here before CreateSession and sent with every call of the session
    # (its creation and re-creations too), so a proxy hashing on it routes them to one replica
    key: str
    # its ControllerSpec.fleet ("" = none), and the last state and target a drive sent for it
    # (where a fleet that moves makes it an obstacle again)
    fleet: str = ""
    state: Optional[list] = None
    target: Optional[list] = None


class Client:
    """A channel to a neuropilot server at ``address`` (``host:port``), or to several replicas
    (``address`` a list of them).

    ``root_cert`` (a PEM file path or the PEM bytes) makes it a TLS channel that trusts that root;
    without it the channel is plaintext. ``token`` is sent with every call as the metadata
    ``authorization: Bearer TOKEN``. ``options`` are gRPC channel options, e.g.
    ``[("grpc.ssl_target_name_override", "localhost")]``. ``stub`` is the generated
    ``ControllerStub`` on the channel, for every RPC without a helper here. Use it as a context
    manager, or call ``close()``, to close the channel.

    **Replicas.** With several addresses the client keeps one channel per address and each
    session on the replica that created it (session affinity): ``create_session`` takes the
    healthy replicas in turn (health of ``neuropilot.v1.Controller`` SERVING) and remembers the
    request. When the replica serving a ``drive`` says ``draining``, the session is created again
    on another healthy replica and primed with one tick while the draining one still answers,
    then the loop switches to it; when the replica becomes UNAVAILABLE, the same happens at once.
    Either way the loop carries on from the last state it saw (``DriveResult.failovers`` counts
    the moves). The sessions of one fleet (``ControllerSpec.fleet``) live on one replica,
    since they must see each other: the first decides where, and when one moves the others move
    with it, each made again there and primed with one tick at the last state a drive sent for
    it. Clients with the same addresses agree on a fleet's replica (rendezvous hashing of the
    fleet's name over the addresses, ``fleet_rank``), and every session of a fleet sends one
    ``x-session-id`` (``fleet_key``), so a fleet whose robots run separate clients, directly or
    through a proxy, lives on one replica too. With one address (a server, or a proxy in front of replicas) a session is made
    again through it. The helpers here (``drive``, ``learn``, ``update_world``, ``get_session``,
    ``close``) take the id ``create_session`` returned and follow the session wherever it moved.
    Every call of a session, its creation included, carries the metadata ``x-session-id``: a
    key the client makes per session, for an L7 proxy to route on. ``stub`` and ``channel`` are
    those of the first ready address.
    """

    def __init__(
        self,
        address: Union[str, Sequence[str]],
        token: Optional[str] = None,
        root_cert: Union[str, os.PathLike, bytes, None] = None,
        *,
        options: Optional[Sequence[tuple[str, Any]]] = None,
    ):
        addresses = [address] if isinstance(address, str) else list(address)
        if not addresses or not all(isinstance(a, str) and a for a in addresses):
            raise ValueError(f"address: {address!r} is not an address or a list of them")
        self.addresses = addresses
        self.address = addresses[0]
        self._replicas = [_Replica(a, token, root_cert, options) for a in addresses]
        self._sessions: dict = {}
        # world_id -> the last WorldSpec sent for it, and the replica that holds it
        self._world_specs: dict = {}
        self._world_replica: dict = {}
        # fleet name -> the replica its sessions live on (they must see each other)
        self._fleet_replica: dict = {}
        self._fleet_lock = threading.RLock()
        self._turn = 0
        self._use(0)

    def _use(self, i: int) -> None:
        r = self._replicas[i]
        self.address, self._channel, self.channel, self.stub = r.address, r.raw, r.channel, r.stub

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def wait_ready(self, timeout: Optional[float] = 30.0) -> "Client":
        """Blocks until a channel is connected (with several addresses: until at least one is;
        ``stub`` and ``channel`` are then the first ready one's). ``grpc.FutureTimeoutError``
        after ``timeout``."""
        if len(self._replicas) == 1:
            grpc.channel_ready_future(self._channel).result(timeout=timeout)
            return self
        futures = [grpc.channel_ready_future(r.raw) for r in self._replicas]
        deadline = None if timeout is None else time.monotonic() + timeout
        try:
            while True:
                for i, f in enumerate(futures):
                    if f.done() and f.exception() is None:
                        self._use(i)
                        return self
                if deadline is not None and time.monotonic() >= deadline:
                    raise grpc.FutureTimeoutError()
                # the futures complete on gRPC's threads; this thread only looks now and then
                time.sleep(0.01)
        finally:
            for f in futures:
                if not f.done():
                    f.cancel()

    def create_session(
        self,
        world=None,
        plant=None,
        controller=None,
        *,
        world_ref: Optional[str] = None,
        timeout: Optional[float] = None,
    ):
        """``CreateSession`` with the given ``WorldSpec``, ``PlantSpec`` and optional
        ``ControllerSpec``; returns the ``SessionInfo``. With several replicas, on the next
        healthy one in turn (UNAVAILABLE when none takes it).

        ``world_ref`` in place of ``world`` names a live world by its ``SessionInfo.world_id``
        (a fleet sends its map once): the session is made on the replica that holds that world,
        and the client remembers the last ``WorldSpec`` it sent for that id, so that a session
        moved to another replica is made there from the spec itself."""
        if (world is None) == (world_ref is None):
            raise ValueError("create_session: give world or world_ref (one of them)")
        request = pb2.CreateSessionRequest(plant=plant)
        if world is not None:
            request.world.CopyFrom(world)
        else:
            request.world_ref = world_ref
        if controller is not None:
            request.controller.CopyFrom(controller)
        fleet = request.controller.fleet
        key = fleet_key(fleet) if fleet else uuid.uuid4().hex
        if fleet and len(self._replicas) > 1:
            # a fleet's sessions live on one replica, the same for every client (rendezvous
            # hashing): the first of the fleet's order that serves
            with self._fleet_lock:
                info, i = self._create_in(self._fleet_ranked(fleet), request, key, timeout=timeout)
        elif world_ref is not None and len(self._replicas) > 1 and world_ref in self._world_replica:
            info, i = self._create_in([self._world_replica[world_ref]], request, key, timeout=timeout)
        else:
            info, i = self._create(request, key, timeout=timeout)
        # what makes the session again elsewhere: the world's spec, which every replica takes
        remembered = request
        if world is not None:
            self._world_specs[info.world_id] = world
        elif world_ref in self._world_specs:
            remembered = pb2.CreateSessionRequest()
            remembered.CopyFrom(request)
            remembered.world.CopyFrom(self._world_specs[world_ref])
            remembered.ClearField("world_ref")
            self._world_specs.setdefault(info.world_id, self._world_specs[world_ref])
        self._world_replica[info.world_id] = i
        self._sessions[info.session_id] = _Session(remembered, i, info.session_id, key, fleet)
        if fleet:
            with self._fleet_lock:
                moved = self._fleet_replica.get(fleet, i) != i
                self._fleet_replica[fleet] = i
                if moved:
                    # the fleet's replica stopped serving: its other sessions here follow
                    self._follow_fleet(info.session_id)
        return info

    def _fleet_ranked(self, fleet: str, avoid: Optional[int] = None) -> list:
        """The replicas in ``fleet``'s order (``fleet_rank``), ``avoid`` last."""
        order = sorted(range(len(self._replicas)),
                       key=lambda i: (-fleet_rank(fleet, self._replicas[i].address), i))
        if avoid is not None:
            order = [i for i in order if i != avoid] + [avoid]
        return order

    def _create(self, request, key: str, *, timeout=None, avoid: Optional[int] = None):
        """Creates ``request`` on a replica, trying them in turn from the next one (skipping
        ``avoid`` while another is healthy): ``(SessionInfo, replica index)``."""
        if len(self._replicas) == 1:
            # one address (a server, or a proxy in front of replicas): no choice to make here
            r = self._replicas[0]
            return r.stub.CreateSession(request, timeout=timeout, metadata=_key(key)), 0
        return self._create_in(self._order(avoid), request, key, timeout=timeout)

    def _order(self, avoid: Optional[int] = None) -> list:
        """The replicas to try for a new session: in turn from the next one, ``avoid`` last."""
        n = len(self._replicas)
        order = [(self._turn + k) % n for k in range(n)]
        self._turn = (self._turn + 1) % n
        if avoid is not None:
            order = [i for i in order if i != avoid] + [avoid]
        return order

    def _create_in(self, order, request, key: str, *, timeout=None):
        """Creates ``request`` on the first replica of ``order`` that is healthy and takes it."""
        last: Optional[grpc.RpcError] = None
        for i in order:
            r = self._replicas[i]
            if not r.healthy():
                continue
            try:
                return r.stub.CreateSession(request, timeout=timeout, metadata=_key(key)), i
            except grpc.RpcError as e:
                # a replica that started draining meanwhile, or went away: the next one
                if e.code() != grpc.StatusCode.UNAVAILABLE:
                    raise
                last = e
        if last is not None:
            raise last
        raise _NoReplica(f"no replica of {self.addresses} is healthy")

    def _prepare(self, order, request, key, state, target):
        """Creates ``request`` elsewhere and primes it with one tick at ``state`` (its world
        built, its field relaxed for ``target``), so that switching to it costs about one warm
        tick: ``(SessionInfo, replica index)``. Runs on a helper thread while the draining
        replica still answers."""
        info, i = self._create_in(order, request, key)
        prime = pb2.ControlRequest(session_id=info.session_id, seq=0, state=state, target=target)
        call = self._replicas[i].stub.StreamControl(iter([prime]), metadata=_key(key))
        try:
            next(iter(call), None)
        except grpc.RpcError:
            pass  # a failed prime is no loss: the drive's own first tick there says what is wrong
        finally:
            call.cancel()
        return info, i

    def _adopt(self, session_id: str, info, i: int, *, close_old: bool) -> None:
        """Session ``session_id`` lives as ``info`` on replica ``i`` from now on; with
        ``close_old`` the session left on the draining replica is closed in the background."""
        s = self._sessions[session_id]
        if close_old:
            stub, old, key = self._replicas[s.replica].stub, s.server_id, s.key

            def close():
                try:
                    stub.CloseSession(pb2.SessionRef(session_id=old), timeout=10, metadata=_key(key))
                except grpc.RpcError:
                    pass

            threading.Thread(target=close, daemon=True).start()
        s.replica, s.server_id = i, info.session_id

    def _where(self, session_id: str):
        """The stub, server-side id and metadata of session ``session_id``."""
        s = self._sessions.get(session_id)
        if s is None:
            return self.stub, session_id, _key(session_id)
        return self._replicas[s.replica].stub, s.server_id, _key(s.key)

    def _move(self, session_id: str) -> None:
        """Creates session ``session_id`` again on another healthy replica (a fleet's member: on
        the replica its fleet moved to, if it has moved already)."""
        s = self._sessions[session_id]
        order = self._fleet_order(s)
        if order is not None:
            info, i = self._create_in(order, s.request, s.key)
        else:
            info, i = self._create(s.request, s.key, avoid=s.replica)
        self._adopt(session_id, info, i, close_old=False)

    def _fleet_order(self, s: _Session) -> Optional[list]:
        """Where a moving fleet member goes: its fleet's replica when the fleet has moved there
        already (and it serves), else the next of the fleet's order; None for other sessions."""
        if not s.fleet:
            return None
        home = self._fleet_replica.get(s.fleet)
        if home is not None and home != s.replica and self._replicas[home].healthy():
            return [home]
        return self._fleet_ranked(s.fleet, avoid=s.replica)

    def _follow_fleet(self, session_id: str) -> None:
        """Session ``session_id`` of a fleet has moved: every other session of its fleet moves to
        the same replica, made again there and primed with one tick at the last state a drive
        sent for it (so the robots see each other there as they did)."""
        s = self._sessions[session_id]
        if not s.fleet:
            return
        with self._fleet_lock:
            self._fleet_replica[s.fleet] = s.replica
            for other, t in list(self._sessions.items()):
                if other == session_id or t.fleet != s.fleet or t.replica == s.replica:
                    continue
                if t.state is not None:
                    info, i = self._prepare([s.replica], t.request, t.key, t.state, t.target)
                else:
                    info, i = self._create_in([s.replica], t.request, t.key)
                # not closed on the old replica: a drive may still stream there, and switches
                # over by itself at its next reply
                self._adopt(other, info, i, close_old=False)

    def get_session(self, session_id: str, *, timeout: Optional[float] = None):
        """``GetSession`` of a session, wherever it lives now."""
        stub, sid, md = self._where(session_id)
        return stub.GetSession(pb2.SessionRef(session_id=sid), timeout=timeout, metadata=md)

    def update_world(self, session_id: str, world, *, timeout: Optional[float] = None):
        """``UpdateWorld``; the world is remembered, so a session created again elsewhere gets
        it."""
        stub, sid, md = self._where(session_id)
        info = stub.UpdateWorld(pb2.UpdateWorldRequest(session_id=sid, world=world), timeout=timeout, metadata=md)
        s = self._sessions.get(session_id)
        if s is not None:
            s.request.world.CopyFrom(world)
            # the session's new world has an id of its own, which world_ref may name
            self._world_specs[info.world_id] = s.request.world
            self._world_replica[info.world_id] = s.replica
        return info

    def close(self, session_id: Optional[str] = None, *, timeout: Optional[float] = None):
        """With a session id: ``CloseSession``, returning the session's last ``SessionInfo``.
        Without: closes the channels."""
        if session_id is None:
            for r in self._replicas:
                r.raw.close()
            return None
        stub, sid, md = self._where(session_id)
        info = stub.CloseSession(pb2.SessionRef(session_id=sid), timeout=timeout, metadata=md)
        self._sessions.pop(session_id, None)
        return info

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
        (``ControllerSpec.adapt``) learns from. With replicas, a replica that becomes
        UNAVAILABLE or says ``draining`` hands the session to another one, and the loop goes on
        from the last state (``failovers``). Server errors raise ``grpc.RpcError``."""
        run = DriveResult(states=[[float(x) for x in start]])
        target = [float(x) for x in target]
        # a session this client made can be made again: on another replica, or through the one
        # address (a proxy in front of replicas) on whichever replica that routes it to
        movable = session_id in self._sessions
        # each move is to another healthy replica; a loop that keeps moving has nowhere to go
        max_moves = 4 * len(self._replicas)

        def request(seq: int, state: list, **first) -> Any:
            if send_time:
                first["time"] = seq * dt
            return pb2.ControlRequest(seq=seq, state=state, **first)

        # a session being created again elsewhere while a draining replica still answers
        helper = concurrent.futures.ThreadPoolExecutor(max_workers=1) if movable else None
        pending: Optional[concurrent.futures.Future] = None
        tried: Optional[float] = None
        try:
            while True:
                stub, sid, md = self._where(session_id)
                # the replica this stream is on (a fleet that moves may move the session meanwhile)
                here = self._sessions[session_id].replica if movable else None
                outbox: queue.Queue = queue.Queue()

                def requests(outbox=outbox) -> Iterator[Any]:
                    while True:
                        r = outbox.get()
                        if r is None:
                            return
                        yield r

                # a stream (the first, or one on the replica the session moved to) starts from
                # the last state without a reply, with the session and the target
                outbox.put(request(len(run.replies), run.states[-1], session_id=sid, target=target))
                if movable:
                    self._sessions[session_id].state = run.states[-1]
                    self._sessions[session_id].target = target
                call = stub.StreamControl(requests(), timeout=timeout, metadata=md)
                move = False
                try:
                    for reply in call:
                        if reply.seq != len(run.replies):
                            raise RuntimeError(f"reply to seq {reply.seq}, expected {len(run.replies)}")
                        run.replies.append(reply)
                        if reply.reached:
                            run.reached = True
                            return run
                        if reply.stalled:
                            run.stalled = True
                            return run
                        if run.steps >= max_steps:
                            return run
                        state = [float(x) for x in plant_step(run.states[-1], list(reply.control), dt)]
                        run.states.append(state)
                        if movable and self._sessions[session_id].replica != here:
                            move = True  # moved with its fleet: the next state goes there
                            break
                        due = tried is None or time.monotonic() - tried >= _RETRY_PREPARE
                        if reply.draining and movable and pending is None and due and run.failovers < max_moves:
                            # the replica still answers: the session is made elsewhere meanwhile
                            # (again after a pause, if no replica took it: one may become ready)
                            tried = time.monotonic()
                            s = self._sessions[session_id]
                            order = self._fleet_order(s) or self._order(s.replica)
                            pending = helper.submit(self._prepare, order, s.request, s.key, state, target)
                        if pending is not None and pending.done():
                            if pending.exception() is None:
                                move = True  # ready elsewhere: the next state goes there
                                break
                            pending = None  # not made: the draining replica goes on
                        outbox.put(request(run.steps, state))
                        if movable:
                            self._sessions[session_id].state = state
                    else:
                        if not movable:
                            raise RuntimeError("the server ended the control stream early")
                        move = True
                except grpc.RpcError as e:
                    # NOT_FOUND: the replica no longer knows the session (restarted or, behind a
                    # proxy, another replica the session's key is routed to now)
                    if not (movable and e.code() in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.NOT_FOUND)):
                        raise
                    move = True
                finally:
                    outbox.put(None)
                    call.cancel()
                if not move:
                    return run
                if run.failovers >= max_moves:
                    raise _NoReplica(f"session {session_id} moved {run.failovers} times without finishing")
                if self._sessions[session_id].replica != here:
                    # its fleet moved it already: the session made there is the one to go on with
                    if pending is not None:
                        key = self._sessions[session_id].key
                        pending.add_done_callback(lambda f, key=key: self._close_unused(f, key))
                        pending = None
                    run.failovers += 1
                    continue
                prepared = None
                if pending is not None:
                    # the replica went away (or the session is ready elsewhere): the prepared one
                    try:
                        prepared = pending.result()
                    except grpc.RpcError:
                        prepared = None
                    pending = None
                with self._fleet_lock:
                    if prepared is not None:
                        self._adopt(session_id, *prepared, close_old=True)
                    else:
                        self._move(session_id)
                    self._follow_fleet(session_id)
                run.failovers += 1
        finally:
            if helper is not None:
                if pending is not None:
                    # the drive ended first: the session prepared elsewhere is not needed
                    key = self._sessions[session_id].key
                    pending.add_done_callback(lambda f: self._close_unused(f, key))
                helper.shutdown(wait=False)

    def _close_unused(self, future, key: str) -> None:
        if future.cancelled() or future.exception() is not None:
            return
        info, i = future.result()
        try:
            self._replicas[i].stub.CloseSession(pb2.SessionRef(session_id=info.session_id), timeout=10,
                                                metadata=_key(key))
        except grpc.RpcError:
            pass

    def learn(self, session_id: str, samples: int, *, timeout: Optional[float] = None, **options) -> Iterator[Any]:
        """``Learn`` with ``LearnRequest(session_id, samples, **options)`` (``seed``, ``save_as``,
        ``overwrite``, ``report_every``, ``schedule``, ...): yields each ``LearnProgress``; the last has
        ``done = True``. Closing the iterator early cancels the call (the server keeps the
        weights learned so far)."""
        stub, sid, md = self._where(session_id)
        request = pb2.LearnRequest(session_id=sid, samples=samples, **options)
        return self._stream(stub.Learn, request, timeout, md)

    @staticmethod
    def _stream(rpc, request, timeout, metadata=None) -> Iterator[Any]:
        call = rpc(request, timeout=timeout, metadata=metadata)
        try:
            yield from call
        finally:
            call.cancel()


class _NoReplica(grpc.RpcError):
    """No replica could take the session (all unhealthy, or it kept moving)."""

    def __init__(self, message: str):
        super().__init__(message)
        self._message = message

    def code(self) -> grpc.StatusCode:
        return grpc.StatusCode.UNAVAILABLE

    def details(self) -> str:
        return self._message

    def __str__(self) -> str:
        return self._message
