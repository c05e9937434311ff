"""A plant simulator in a Python process, over the shared-memory protocol of ``neuropilot plant``.

    from neuropilot_client import ShmPlant, RotationPlant

    with ShmPlant("arm1", RotationPlant().rk4, dim=2, controls=4, dt=0.005,
                  initial=[0.9, 0.9]) as plant:
        ...  # Drive{shm_plant: "arm1"} or Learn{shm_plant: "arm1"} over gRPC

The layouts, names and settings here are the Rust side's (``src/shm/wire.rs``); the package's
tests compare them with what ``neuropilot export wire`` prints, so a change on either side fails.
Needs the ``sim`` extra (``iceoryx2``); importing this module without it works, creating a plant
says what to install.

The protocol, as the plant process keeps it:

- the plant publishes its state (``PlantState``) on ``neuropilot/<name>/state`` and wakes the
  controller with event ``EVENT_STATE`` on ``…/from_plant``; it never publishes controls;
- *lock-step* (default): it integrates one ``dt`` only when the control answering its current
  ``seq`` arrives (``ControlMsg`` on ``…/control``, woken by ``…/to_plant``), so a run is
  reproducible whatever the load; with ``rate`` it steps in real time with the latest control;
- while nothing else is published it repeats its state flagged ``HEARTBEAT`` every ``heartbeat``
  seconds (10 ms); after ``controller_timeout`` (0.25 s) without a control it applies zero
  control and flags ``HOLDING``; its last message is flagged ``STOPPING``;
- a control flagged ``RESET`` carries a state: the simulator is placed there (``reset``) and
  publishes it as its next step without integrating (``seq + 1``, time unchanged).
"""

from __future__ import annotations

import ctypes
import math
import os
import queue
import threading
import time
from typing import Callable, Optional, Sequence

MAX_DIM = 8
MAX_CONTROLS = 16
MAX_NAME_LEN = 64

#: Event ids on ``…/to_plant`` (controller → plant) and ``…/from_plant`` (plant → controller).
EVENT_CONTROL = 1
EVENT_PING = 2
EVENT_STATE = 1
EVENT_PONG = 2

#: Status bits of a ``PlantState``.
HEARTBEAT = 1
HOLDING = 2
STOPPING = 4

#: Flag bits of a ``ControlMsg``.
REACHED = 1
RESET = 2

#: Settings every publish-subscribe service is opened with (both sides must agree).
PUBSUB = {
    "enable_safe_overflow": True,
    "subscriber_max_buffer_size": 4,
    "history_size": 0,
    "max_publishers": 4,
    "max_subscribers": 8,
    "max_nodes": 16,
}
#: The control service's settings: one publisher at most, so a plant has one commanding
#: controller (iceoryx2 refuses a second publisher).
CONTROL_PUBSUB = {**PUBSUB, "max_publishers": 1}
#: Settings every event service is opened with.
EVENT = {
    "max_notifiers": 8,
    "max_listeners": 8,
    "max_nodes": 16,
    "event_id_max_value": 8,
}
#: A plant process's defaults.
DEFAULT_HEARTBEAT = 0.010
DEFAULT_CONTROLLER_TIMEOUT = 0.250


class PlantState(ctypes.Structure):
    """The plant's state as the plant publishes it (112 bytes)."""

    _fields_ = [
        ("seq", ctypes.c_uint64),
        ("timestamp_ns", ctypes.c_uint64),
        ("time", ctypes.c_double),
        ("round_trip_ns", ctypes.c_uint64),
        ("pid", ctypes.c_uint32),
        ("dim", ctypes.c_uint32),
        ("controls", ctypes.c_uint32),
        ("status", ctypes.c_uint32),
        ("state", ctypes.c_double * MAX_DIM),
    ]

    @staticmethod
    def type_name() -> str:
        return "neuropilot.shm.PlantState.v1"


class ControlMsg(ctypes.Structure):
    """A control vector answering one plant state (160 bytes)."""

    _fields_ = [
        ("seq", ctypes.c_uint64),
        ("timestamp_ns", ctypes.c_uint64),
        ("tick_ns", ctypes.c_uint64),
        ("dim", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("control", ctypes.c_double * MAX_CONTROLS),
    ]

    @staticmethod
    def type_name() -> str:
        return "neuropilot.shm.ControlMsg.v1"


def service_names(name: str) -> dict:
    """The iceoryx2 service and node names of plant ``name`` (validated)."""
    validate_name(name)
    s = lambda suffix: f"neuropilot/{name}/{suffix}"  # noqa: E731
    return {
        "state": s("state"),
        "control": s("control"),
        "to_plant": s("to_plant"),
        "from_plant": s("from_plant"),
        "ping": s("ping"),
        "pong": s("pong"),
        "plant_node": f"neuropilot-plant/{name}",
    }


_NAME_CHARS = set("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_-.")


def validate_name(name: str) -> None:
    """Raises ``ValueError`` unless ``name`` is 1 to 64 characters of ``A-Z a-z 0-9 _ - .``,
    not starting with ``.`` or ``-`` (the Rust side's rule)."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"plant name {name!r}: empty")
    if len(name) > MAX_NAME_LEN:
        raise ValueError(f"plant name {name!r}: {len(name)} characters, at most {MAX_NAME_LEN}")
    bad = next((c for c in name if c not in _NAME_CHARS), None)
    if bad is not None:
        raise ValueError(f"plant name {name!r}: character {bad!r} is not allowed (use A-Z a-z 0-9 _ - .)")
    if name[0] in ".-":
        raise ValueError(f"plant name {name!r}: must not start with '.' or '-'")


def monotonic_ns() -> int:
    """CLOCK_MONOTONIC in nanoseconds: the clock the Rust side stamps with."""
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


def _iox2():
    try:
        import iceoryx2  # noqa: PLC0415 (imported lazily: the base install has no iceoryx2)
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError(
            'ShmPlant needs the "sim" extra: pip install "neuropilot-client[sim]" '
            '(from the repository: pip install "./clients/python[sim]")'
        ) from e
    return iceoryx2


class PlantAlreadyRunning(RuntimeError):
    """A live plant process already uses the name."""


class ShmPlant:
    """A plant simulator served over shared memory exactly as ``neuropilot plant`` serves one.

    ``step(state, control, dt) -> next_state`` integrates one step (the client's ``plant_step``
    convention, so ``RotationPlant().rk4`` plugs in); ``initial`` is the first state;
    ``reset(state) -> state`` places the simulator at a state (for the service's babbling resets
    and :meth:`place`; default: take the state as given). ``run()`` serves until stopped;
    ``start()``/``stop()`` (or ``with``) serve on a background thread. The service owns nothing
    of the plant: ``Drive{shm_plant}`` takes the start and ``dt`` from here.
    """

    def __init__(
        self,
        name: str,
        step: Callable[[Sequence[float], Sequence[float], float], Sequence[float]],
        *,
        dim: int,
        controls: int,
        dt: float,
        initial: Sequence[float],
        reset: Optional[Callable[[Sequence[float]], Sequence[float]]] = None,
        rate: Optional[float] = None,
        controller_timeout: float = DEFAULT_CONTROLLER_TIMEOUT,
        heartbeat: float = DEFAULT_HEARTBEAT,
        max_steps: Optional[int] = None,
        exit_when_reached: bool = False,
        record_latency: bool = False,
        spin: float = 0.0005,
        model: Optional[str] = None,
    ):
        self.names = service_names(name)
        self.name = name
        if not (isinstance(dim, int) and 1 <= dim <= MAX_DIM):
            raise ValueError(f"dim {dim!r}: must be 1..{MAX_DIM}")
        if not (isinstance(controls, int) and 1 <= controls <= MAX_CONTROLS):
            raise ValueError(f"controls {controls!r}: must be 1..{MAX_CONTROLS}")
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt {dt!r}: must be a positive number of seconds")
        if rate is not None and not (math.isfinite(rate) and 0 < rate <= 1e6):
            raise ValueError(f"rate {rate!r}: must be in (0, 1e6] Hz")
        if not (heartbeat > 0 and controller_timeout > 0):
            raise ValueError("heartbeat and controller timeout must be positive")
        if heartbeat > 0.05:
            raise ValueError(f"heartbeat {heartbeat} s: at most 0.05 s (the service's liveness check)")
        self.dim, self.controls, self.dt = dim, controls, float(dt)
        self.step_fn = step
        self.reset_fn = reset if reset is not None else (lambda s: list(s))
        self.rate = rate
        self.controller_timeout = float(controller_timeout)
        self.heartbeat = float(heartbeat)
        self.max_steps = max_steps
        self.exit_when_reached = exit_when_reached
        self.record_latency = record_latency
        self.spin = float(spin)
        self.model = model or f"python: {getattr(step, '__qualname__', type(step).__name__)}"
        self._q = self._checked("initial", initial)
        self._stop = threading.Event()
        self._requests: "queue.Queue" = queue.Queue()
        self._thread: Optional[threading.Thread] = None
        self._ready = threading.Event()
        self._error: Optional[BaseException] = None
        self._report: Optional[dict] = None
        self._lock = threading.Lock()
        self._serving = False
        self._signalled = False
        self._rtt: list = []
        self._ticks: list = []
        self._first_control: Optional[float] = None
        self._stats: dict = {}

    # -- public interface -------------------------------------------------------------------

    def run(self) -> dict:
        """Serves in this thread until stopped (``stop()`` from another thread, SIGINT or
        SIGTERM on the main thread, the step budget, or ``exit_when_reached``); returns the
        report ``neuropilot plant`` prints."""
        restore = self._catch_sigterm()
        try:
            return self._serve()
        except KeyboardInterrupt:
            return self._report_now("signal")
        finally:
            restore()

    def start(self) -> "ShmPlant":
        """Serves on a background thread; returns once the first state is published (raises
        what kept it from starting, e.g. :class:`PlantAlreadyRunning`)."""
        if self._thread is not None:
            raise RuntimeError(f"plant {self.name!r} is already started")
        self._stop.clear()
        self._ready.clear()
        self._thread = threading.Thread(target=self._background, name=f"shm-plant-{self.name}", daemon=True)
        self._thread.start()
        self._ready.wait()
        if self._error is not None:
            self._thread.join()
            self._thread = None
            err, self._error = self._error, None
            raise err
        return self

    def stop(self, timeout: float = 5.0) -> Optional[dict]:
        """Stops the background thread (publishing STOPPING) and returns the report; re-raises
        an error that ended it."""
        self._stop.set()
        t = self._thread
        if t is not None:
            t.join(timeout)
            self._thread = None
        if self._error is not None:
            err, self._error = self._error, None
            raise err
        return self._report

    def __enter__(self) -> "ShmPlant":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def take_latency(self) -> tuple:
        """With ``record_latency``: the round trips (state published → its control received)
        and the controller's tick times (``ControlMsg.tick_ns``) of the controls answered since
        the last call, in nanoseconds; the lists start afresh."""
        with self._lock:
            rtt, ticks = self._rtt, self._ticks
            self._rtt, self._ticks = [], []
        return rtt, ticks

    @property
    def report(self) -> Optional[dict]:
        """The report of the last run (None while none has ended)."""
        return self._report

    @property
    def state(self) -> list:
        """The simulator's current state."""
        with self._lock:
            return list(self._q)

    def place(self, state: Sequence[float], timeout: float = 5.0) -> list:
        """Places the simulator at ``state`` (through ``reset``) and publishes the placed state
        as the next step (``seq + 1``, time unchanged), as a RESET does. Meant for between
        drives, while no controller is attached (one that is would see its plant jump).
        Returns the placed state."""
        s = self._checked("state", state)
        if not self._serving:
            placed = self._checked("reset(state)", self.reset_fn(s))
            with self._lock:
                self._q = placed
            return list(placed)
        done = threading.Event()
        box: dict = {}
        self._requests.put((s, done, box))
        if not done.wait(timeout):
            raise TimeoutError(f"plant {self.name!r} did not take the placement within {timeout} s")
        if "error" in box:
            raise box["error"]
        return box["state"]

    # -- the loop ---------------------------------------------------------------------------

    def _checked(self, what: str, v) -> list:
        try:
            out = [float(x) for x in v]
        except TypeError as e:
            raise ValueError(f"{what}: {v!r} is not a sequence of numbers") from e
        if len(out) != self.dim:
            raise ValueError(f"{what}: {len(out)} entries, the plant has {self.dim}")
        if not all(math.isfinite(x) for x in out):
            raise ValueError(f"{what}: {out} is not finite")
        return out

    def _catch_sigterm(self):
        import signal  # noqa: PLC0415

        if threading.current_thread() is not threading.main_thread():
            return lambda: None
        previous = signal.getsignal(signal.SIGTERM)

        def on_term(signum, frame):  # noqa: ARG001
            self._stop.set()
            self._signalled = True

        signal.signal(signal.SIGTERM, on_term)
        return lambda: signal.signal(signal.SIGTERM, previous)

    def _background(self) -> None:
        try:
            self._serve()
        except BaseException as e:  # noqa: BLE001 - handed to stop()/start()
            self._error = e
        finally:
            self._ready.set()

    def _report_now(self, exit_reason: str) -> dict:
        r = dict(self._stats)
        r["exit"] = exit_reason
        with self._lock:
            r["state"] = list(self._q)
        t0 = self._first_control
        if t0 is not None:
            r["active_seconds"] = time.monotonic() - t0
            if r["active_seconds"] > 0:
                r["loop_hz"] = r["steps"] / r["active_seconds"]
        if self.record_latency:
            r["round_trip"] = _latency_stats(self._rtt)
            r["tick"] = _latency_stats(self._ticks)
        self._report = r
        return r

    def _serve(self) -> dict:
        iox2 = _iox2()
        iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
        names = self.names
        node = (
            iox2.NodeBuilder.new()
            .config(iceoryx2_config(iox2))
            .name(iox2.NodeName.new(names["plant_node"]))
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
            .create(iox2.ServiceType.Ipc)
        )
        me = os.getpid()
        cleanup = node.try_cleanup_dead_nodes()
        stale = getattr(cleanup, "cleanups", 0)
        others = [p for p in _live_nodes_named(iox2, names["plant_node"]) if p != me]
        if others:
            raise PlantAlreadyRunning(f"a plant named {self.name!r} is already running (pid {others[0]})")

        def pubsub(service, payload):
            settings = CONTROL_PUBSUB if payload is ControlMsg else PUBSUB
            b = node.service_builder(iox2.ServiceName.new(service)).publish_subscribe(payload)
            b = (
                b.enable_safe_overflow(settings["enable_safe_overflow"])
                .subscriber_max_buffer_size(settings["subscriber_max_buffer_size"])
                .history_size(settings["history_size"])
                .max_publishers(settings["max_publishers"])
                .max_subscribers(settings["max_subscribers"])
                .max_nodes(settings["max_nodes"])
            )
            return _retry(f"opening service {service}", b.open_or_create)

        def event(service):
            b = (
                node.service_builder(iox2.ServiceName.new(service))
                .event()
                .max_notifiers(EVENT["max_notifiers"])
                .max_listeners(EVENT["max_listeners"])
                .max_nodes(EVENT["max_nodes"])
                .event_id_max_value(EVENT["event_id_max_value"])
            )
            return _retry(f"opening service {service}", b.open_or_create)

        state_pub = pubsub(names["state"], PlantState).publisher_builder().create()
        wake_ctrl = event(names["from_plant"]).notifier_builder().create()
        control_sub = pubsub(names["control"], ControlMsg).subscriber_builder().create()
        ping_sub = pubsub(names["ping"], PlantState).subscriber_builder().create()
        pong_pub = pubsub(names["pong"], PlantState).publisher_builder().create()
        listener = event(names["to_plant"]).listener_builder().create()
        ev_state = iox2.EventId.new(EVENT_STATE)
        ev_pong = iox2.EventId.new(EVENT_PONG)

        n, m = self.dim, self.controls
        msg = PlantState(pid=me, dim=n, controls=m)
        with self._lock:
            q = list(self._q)
        for i in range(n):
            msg.state[i] = q[i]
        zero = [0.0] * m
        u = list(zero)
        self._stats = {
            "name": self.name,
            "model": self.model,
            "mode": "lock-step" if self.rate is None else f"real-time {self.rate} Hz",
            "exit": "signal",
            "steps": 0,
            "time": 0.0,
            "state": list(q),
            "controls_applied": 0,
            "controls_ignored": 0,
            "resets": 0,
            "placements": 0,
            "pings": 0,
            "heartbeats": 0,
            "active_seconds": 0.0,
            "loop_hz": 0.0,
            "round_trip": None,
            "stale_nodes_removed": stale,
        }
        stats = self._stats
        self._rtt = []
        self._ticks = []
        self._first_control = None
        self._signalled = False
        period = None if self.rate is None else 1.0 / self.rate
        now = time.monotonic()
        last_heard = now
        published_at = now
        next_step = None if period is None else now + period
        have_control = False

        def publish():
            nonlocal published_at
            msg.timestamp_ns = monotonic_ns()
            published_at = time.monotonic()
            state_pub.send_copy(msg)
            wake_ctrl.notify_with_custom_event_id(ev_state)

        def set_state(new):
            with self._lock:
                self._q = new
            for i in range(n):
                msg.state[i] = new[i]

        publish()
        self._serving = True
        self._ready.set()
        exit_reason = "signal"
        try:
            while True:
                if self._stop.is_set():
                    exit_reason = "signal"  # SIGINT, SIGTERM or stop(), as for `neuropilot plant`
                    break
                now = time.monotonic()
                deadline = published_at + self.heartbeat
                if next_step is not None:
                    deadline = min(deadline, next_step)
                if have_control:
                    hold_at = last_heard + self.controller_timeout
                    if hold_at > now:
                        deadline = min(deadline, hold_at)
                wait = max(0.0, deadline - now)
                woke = False
                if have_control and period is None and self.spin > 0 and wait > 0:
                    until = now + min(self.spin, wait)
                    while not woke and time.monotonic() < until:
                        if listener.try_wait():
                            woke = True
                        else:
                            time.sleep(0)  # yield: the controller may need this core
                if not woke:
                    if wait > 0:
                        # in slices, so stop() and place() are taken up promptly
                        listener.timed_wait(iox2.Duration.from_secs_f64(min(wait, 0.005)))
                    else:
                        listener.try_wait()
                # placements asked for by the program (between drives)
                while True:
                    try:
                        req, done, box = self._requests.get_nowait()
                    except queue.Empty:
                        break
                    try:
                        placed = self._checked("reset(state)", self.reset_fn(req))
                        set_state(placed)
                        u = list(zero)
                        msg.seq += 1
                        msg.status = 0
                        stats["placements"] += 1
                        publish()
                        box["state"] = list(placed)
                    except Exception as e:  # noqa: BLE001 - handed to place()
                        box["error"] = e
                    done.set()
                while True:
                    p = ping_sub.receive()
                    if p is None:
                        break
                    ping = PlantState.from_buffer_copy(p.payload().contents)
                    p.delete()
                    pong_pub.send_copy(ping)
                    wake_ctrl.notify_with_custom_event_id(ev_pong)
                    stats["pings"] += 1
                fresh = None
                while True:
                    s = control_sub.receive()
                    if s is None:
                        break
                    c = ControlMsg.from_buffer_copy(s.payload().contents)
                    s.delete()
                    expected = n if c.flags & RESET else m
                    values = list(c.control[: min(c.dim, MAX_CONTROLS)])
                    usable = (
                        c.dim == expected
                        and all(math.isfinite(x) for x in values)
                        and (period is not None or c.seq == msg.seq)
                    )
                    if usable:
                        fresh = (c, values)
                    else:
                        stats["controls_ignored"] += 1
                now = time.monotonic()
                if fresh is not None:
                    c, values = fresh
                    if c.seq == msg.seq:
                        ns = int((now - published_at) * 1e9)
                        msg.round_trip_ns = ns
                        if self.record_latency:
                            self._rtt.append(ns)
                            self._ticks.append(int(c.tick_ns))
                    last_heard = now
                    if self._first_control is None:
                        self._first_control = now
                    if c.flags & RESET:
                        # the simulator's reset: place it, publish the state as the next step
                        set_state(self._checked("reset(state)", self.reset_fn(values)))
                        u = list(zero)
                        have_control = True
                        stats["resets"] += 1
                        msg.seq += 1
                        msg.status = 0
                        publish()
                        continue
                    u = values
                    have_control = True
                    stats["controls_applied"] += 1
                    if self.exit_when_reached and c.flags & REACHED:
                        exit_reason = "reached"
                        break
                if have_control and now - last_heard > self.controller_timeout:
                    have_control = False
                    u = list(zero)
                step_now = fresh is not None if next_step is None else now >= next_step
                if step_now:
                    applied = u if have_control else zero
                    with self._lock:
                        q = list(self._q)
                    set_state(self._checked("step(state, control, dt)", self.step_fn(q, applied, self.dt)))
                    stats["steps"] += 1
                    msg.seq += 1
                    msg.time += self.dt
                    if next_step is not None:
                        next_step += period
                        if next_step < now:
                            next_step = now + period  # fell behind: no burst to catch up
                    msg.status = 0 if have_control else HOLDING
                    publish()
                    if self.max_steps is not None and stats["steps"] >= self.max_steps:
                        exit_reason = "max_steps"
                        break
                elif now - published_at >= self.heartbeat:
                    silent = now - last_heard > self.controller_timeout
                    msg.status = HEARTBEAT | (HOLDING if silent else 0)
                    publish()
                    stats["heartbeats"] += 1
        finally:
            self._serving = False
            msg.status = STOPPING
            try:
                publish()
            except Exception:  # noqa: BLE001 - the last word is best effort
                pass
            stats["time"] = msg.time
            self._report_now(exit_reason)
            # fail pending placements rather than leaving their callers waiting
            while True:
                try:
                    _, done, box = self._requests.get_nowait()
                except queue.Empty:
                    break
                box["error"] = RuntimeError(f"plant {self.name!r} stopped")
                done.set()
            for port in (listener, pong_pub, ping_sub, control_sub, wake_ctrl, state_pub):
                port.delete()
        return self._report


def _retry(what: str, f):
    """Two processes creating one service at the same moment makes one fail transiently."""
    last = None
    for _ in range(100):
        try:
            return f()
        except Exception as e:  # noqa: BLE001 - retried, then raised
            last = e
            time.sleep(0.002)
    raise RuntimeError(f"{what}: {last!r}")


#: The environment variable naming the directory of iceoryx2's files, for the server,
#: ``neuropilot plant`` and ``ShmPlant`` alike.
SHM_DIR_ENV = "NEUROPILOT_SHM_DIR"


def shm_dir() -> str:
    """iceoryx2's directory: ``$NEUROPILOT_SHM_DIR``, else ``/tmp/neuropilot-<uid>`` (the
    server's rule)."""
    return os.environ.get(SHM_DIR_ENV) or f"/tmp/neuropilot-{os.geteuid()}"


def shm_prefix() -> str:
    """The prefix of this user's shared-memory segments (the server's rule)."""
    return f"iox2_np{os.geteuid()}_"


_CONFIG = None


def iceoryx2_config(iox2=None):
    """The iceoryx2 configuration the server uses too: files in ``shm_dir()`` (made private,
    mode 0700, when absent or this user's; refused when another user owns it), segments under
    ``shm_prefix()``."""
    global _CONFIG
    if _CONFIG is not None:
        return _CONFIG
    iox2 = iox2 or _iox2()
    d = shm_dir()
    os.makedirs(d, mode=0o700, exist_ok=True)
    st = os.stat(d)
    if st.st_uid != os.geteuid() or not os.path.isdir(d):
        raise PermissionError(f"{d} is not a directory of this user (uid {os.geteuid()}); set {SHM_DIR_ENV} to one")
    if st.st_mode & 0o077:
        os.chmod(d, 0o700)
    cfg = iox2.config.default()
    cfg.global_cfg.root_path = iox2.Path.new(d if d.endswith("/") else d + "/")
    cfg.global_cfg.prefix = iox2.FileName.new(shm_prefix())
    _CONFIG = cfg
    return cfg


def _live_nodes_named(iox2, node_name: str) -> list:
    """Process ids of the live iceoryx2 nodes called ``node_name``."""
    pids = []
    for state in iox2.Node.list(iox2.ServiceType.Ipc, iceoryx2_config(iox2)):
        if not isinstance(state, iox2.NodeState.Alive):
            continue
        details = state[0].details
        if details is not None and details.name.as_str() == node_name:
            pids.append(int(details.process_id))
    return pids


def _latency_stats(ns: list) -> dict:
    if not ns:
        keys = ("count", "p50_us", "p90_us", "p99_us", "mean_us", "min_us", "max_us")
        return {k: 0 for k in keys}
    s = sorted(ns)

    def q(p):
        return s[round((len(s) - 1) * p)] / 1e3

    return {
        "count": len(s),
        "p50_us": q(0.5),
        "p90_us": q(0.9),
        "p99_us": q(0.99),
        "mean_us": sum(s) / len(s) / 1e3,
        "min_us": s[0] / 1e3,
        "max_us": s[-1] / 1e3,
    }
