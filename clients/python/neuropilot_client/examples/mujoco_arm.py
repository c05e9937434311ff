"""A real physics plant in the loop: a MuJoCo arm in its own process, learned by babbling, then
planned in joint space.

    python -m neuropilot_client.examples.mujoco_arm --out DIR [--server ADDR]
        [--neuropilot BIN] [--targets N] [--samples N]

1. The arm (``arm3.xml``: three hinge joints, velocity servos with gains 2.5, 0.4 and 3.0 and a
   coupling between joints through their tendons) runs in a process of its own behind
   :class:`neuropilot_client.ShmPlant`. The service is told none of that: its plant model is
   ``linear {controls: 3, f: identity}``, and its controls go to the servos unchanged.
2. The joint-space world comes from the physics: a lattice over the joint box, a cell blocked
   where the arm at the cell's centre touches a post by MuJoCo's collision detection (with a
   clearance per link that covers the whole cell), sent as a 3-D occupancy grid with
   ``clearance = 0``.
3. ``Learn{shm_plant}`` babbles against the arm process (the service resets it to random free
   configurations); then the learned session ``Drive{shm_plant}``s the arm to ``--targets``
   configurations drawn uniformly among the free ones of the start's component, and a prewired
   session (the identity assumed) drives the same starts to the same targets as the baseline.

Writes ``DIR/summary.json``, ``DIR/arm.png`` and ``DIR/joint_path.png``; prints progress lines.
Without ``--server`` it starts ``neuropilot serve`` itself (found by ``--neuropilot``,
``$NEUROPILOT_BIN`` or ``PATH``).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

#: The documented full run's babbling samples.
FULL_SAMPLES = 20000


def _plant_process(conn, name: str, start, substeps: int) -> None:
    """The arm behind ShmPlant, in its own process; answers commands from the parent on
    ``conn`` (place, counters, latency, stop) while the plant serves on its own thread."""
    from neuropilot_client.examples.arm import Arm  # noqa: PLC0415
    from neuropilot_client.shm import ShmPlant  # noqa: PLC0415

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops us
    arm = Arm(substeps=substeps)
    arm.reset(start)
    plant = ShmPlant(
        name,
        arm.step,
        dim=3,
        controls=3,
        dt=arm.dt,
        initial=start,
        reset=arm.reset,
        record_latency=True,
        model="mujoco arm3 (velocity servos on coupled tendons)",
    )
    try:
        plant.start()
    except Exception as e:  # noqa: BLE001 - reported to the parent
        conn.send(("error", repr(e)))
        return
    conn.send(("ready", os.getpid()))
    while True:
        try:
            cmd, *args = conn.recv()
        except EOFError:
            break
        try:
            if cmd == "place":
                conn.send(("ok", plant.place(args[0])))
            elif cmd == "counters":
                conn.send(("ok", {"contact_steps": arm.contact_steps, "mj_steps": arm.mj_steps}))
            elif cmd == "latency":
                conn.send(("ok", plant.take_latency()))
            elif cmd == "stop":
                conn.send(("ok", plant.stop()))
                return
        except Exception as e:  # noqa: BLE001 - reported to the parent
            conn.send(("error", repr(e)))
    plant.stop()


class PlantProcess:
    """The parent's handle on the arm process."""

    def __init__(self, name: str, start, substeps: int):
        ctx = mp.get_context("spawn")  # no fork after iceoryx2 or gRPC threads exist
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_plant_process, args=(child, name, list(start), substeps), daemon=True)
        self.proc.start()
        kind, value = self._recv(120)
        if kind != "ready":
            raise RuntimeError(f"the arm process did not start: {value}")
        self.pid = value

    def _recv(self, timeout: float):
        if not self.conn.poll(timeout):
            raise TimeoutError("the arm process did not answer")
        return self.conn.recv()

    def call(self, *cmd, timeout: float = 30):
        self.conn.send(cmd)
        kind, value = self._recv(timeout)
        if kind != "ok":
            raise RuntimeError(f"arm process: {value}")
        return value

    def close(self):
        report = None
        if self.proc.is_alive():
            try:
                report = self.call("stop")
            except Exception:  # noqa: BLE001 - stopping is best effort
                pass
            self.proc.join(10)
        if self.proc.is_alive():
            self.proc.kill()
        return report


def _find_binary(arg):
    for cand in (arg, os.environ.get("NEUROPILOT_BIN"), shutil.which("neuropilot")):
        if cand and Path(cand).exists():
            return str(cand)
    raise SystemExit("neuropilot not found: pass --neuropilot BIN, set NEUROPILOT_BIN or put it on PATH")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _progress(msg: str) -> None:
    print(msg, flush=True)


def _drive(stub, pb2, session_id, target, plant_name, max_steps):
    """One Drive{shm_plant}: (reached, status text, steps, (first step, first stamp, last step,
    last stamp), joint path)."""
    import grpc  # noqa: PLC0415

    path, first, last = [], None, None
    reached, status = False, "ok"
    try:
        for s in stub.Drive(
            pb2.DriveRequest(session_id=session_id, target=list(target), shm_plant=plant_name, max_steps=max_steps)
        ):
            path.append(list(s.state))
            if first is None:
                first = (s.step, s.shm_published_ns)
            last = (s.step, s.shm_published_ns)
            reached = reached or s.reply.reached
    except grpc.RpcError as e:
        status = f"{e.code().name}: {e.details()}"
    return reached, status, path, first, last


def run(args) -> dict:
    import grpc  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415

    from neuropilot_client import Client, pb2  # noqa: PLC0415
    from neuropilot_client.examples import arm as A  # noqa: PLC0415

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cells = [args.cells] * 3
    rng = np.random.default_rng(args.seed)
    geometry = A.Arm()

    t0 = time.monotonic()
    blocked = A.occupancy(geometry, cells)
    _progress(
        f"joint lattice {cells[0]}x{cells[1]}x{cells[2]}: {blocked.mean():.1%} of cells blocked "
        f"(link clearances {', '.join(f'{m:.3f}' for m in A.cell_margins(cells))} m), {time.monotonic() - t0:.1f} s"
    )
    start = [0.0, 0.0, 0.0]
    if blocked[A.cell_of(start, cells)]:
        raise SystemExit("the start configuration is blocked")
    comp = A.component(blocked, A.cell_of(start, cells))
    free = ~blocked
    pairs = 200
    hit = sum(A.segment_touches(geometry, A.random_in(rng, free, cells), A.random_in(rng, free, cells)) for _ in range(pairs))
    straight_blocked = hit / pairs
    _progress(f"straight joint-space segments between random free configurations that collide: {straight_blocked:.0%}")
    targets = [A.random_in(rng, comp, cells) for _ in range(args.targets)]

    server = None
    addr = args.server
    if addr is None:
        binary = _find_binary(args.neuropilot)
        addr = f"127.0.0.1:{_free_port()}"
        server = subprocess.Popen(
            [binary, "serve", "--listen", addr],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    name = f"arm-{os.getpid()}"
    plant = None
    try:
        with Client(addr) as client:
            client.wait_ready(timeout=60)
            stub = client.stub
            plant = PlantProcess(name, start, args.substeps)
            world = pb2.WorldSpec(
                lower=list(A.BOX_LOWER),
                upper=list(A.BOX_UPPER),
                occupancy=pb2.OccupancyGrid(shape=cells, occupied=blocked.ravel(order="F").astype(np.uint8).tobytes()),
                clearance=0.0,
            )
            identity = pb2.PlantSpec(linear=pb2.LinearPlant(controls=3, f=[1, 0, 0, 0, 1, 0, 0, 0, 1]))
            controller = pb2.ControllerSpec(speed=args.speed)
            learned = client.create_session(world, identity, controller)
            prewired = client.create_session(world, identity, controller)
            _progress(
                f"sessions: {learned.neurons} neurons ({learned.active_neurons} active), solver {learned.solver}, "
                f"field {learned.field}"
            )

            # babbling against the arm process
            t_learn = time.monotonic()
            progress = []
            for p in client.learn(learned.session_id, args.samples, seed=args.seed, shm_plant=name):
                progress.append(p)
                _progress(
                    f"learn {p.samples_done}/{p.samples_total}: observed error {p.observed_error_deg:.1f} deg, "
                    f"{p.samples_per_second:.0f} samples/s" + (" (done)" if p.done else "")
                )
            learn_seconds = time.monotonic() - t_learn
            reports = [p for p in progress if not p.done] or progress
            info = stub.GetSession(pb2.SessionRef(session_id=learned.session_id))

            def phase(session_id, label):
                plant.call("latency")  # start the phase's records afresh
                c0 = plant.call("counters")
                runs, steps, seconds = [], 0, 0.0
                q = start
                for i, target in enumerate(targets):
                    plant.call("place", q)
                    reached, status, path, first, last = _drive(stub, pb2, session_id, target, name, args.max_steps)
                    if first and last and last[1] > first[1]:
                        steps += last[0] - first[0]
                        seconds += (last[1] - first[1]) * 1e-9
                    runs.append({"start": q, "target": target, "reached": reached, "status": status, "path": path})
                    _progress(
                        f"{label} drive {i + 1}/{len(targets)}: {'reached' if reached else 'not reached'} "
                        f"in {len(path)} steps" + ("" if status == "ok" else f" ({status})")
                    )
                    # the next drive starts where this one was meant to end, for both controllers
                    q = target
                c1 = plant.call("counters")
                rtt, ticks = plant.call("latency")
                return {
                    "runs": runs,
                    "reached": sum(r["reached"] for r in runs),
                    "contacts": c1["contact_steps"] - c0["contact_steps"],
                    "loop_hz": steps / seconds if seconds > 0 else 0.0,
                    "round_trip_p50_us": statistics.median(rtt) / 1e3 if rtt else 0.0,
                    "tick_p50_us": statistics.median(ticks) / 1e3 if ticks else 0.0,
                }

            ours = phase(learned.session_id, "learned")
            base = phase(prewired.session_id, "prewired")
    finally:
        if plant is not None:
            plant.close()
        if server is not None and server.poll() is None:
            server.send_signal(signal.SIGTERM)
            try:
                server.wait(30)
            except subprocess.TimeoutExpired:
                server.kill()

    summary = {
        "targets": len(targets),
        "reached": ours["reached"],
        "contacts": ours["contacts"],
        "straight_blocked_fraction": straight_blocked,
        "lattice": cells,
        "learn": {
            "samples": int(progress[-1].samples_done) if progress else 0,
            "observed_error_first_deg": reports[0].observed_error_deg if reports else None,
            "observed_error_last_deg": reports[-1].observed_error_deg if reports else None,
            "commands": info.commands,
            "seconds": learn_seconds,
            "reports": [
                {"samples_done": p.samples_done, "observed_error_deg": p.observed_error_deg, "error_mean": p.error_mean}
                for p in reports
            ],
        },
        "prewired": {"reached": base["reached"], "contacts": base["contacts"]},
        "loop_hz": ours["loop_hz"],
        "round_trip_p50_us": ours["round_trip_p50_us"],
        "tick_p50_us": ours["tick_p50_us"],
        "blocked_fraction": float(blocked.mean()),
        "link_clearances_m": A.cell_margins(cells),
        "steady_gain": A.steady_gain().tolist(),
        "solver": learned.solver,
        "field": learned.field,
        "drives": [{k: r[k] for k in ("start", "target", "reached", "status")} | {"steps": len(r["path"])} for r in ours["runs"]],
        "prewired_drives": [
            {k: r[k] for k in ("reached", "status")} | {"steps": len(r["path"])} for r in base["runs"]
        ],
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    _pictures(out, geometry, blocked, cells, ours["runs"], base["runs"])
    _progress(
        f"reached {summary['reached']}/{summary['targets']} with {summary['contacts']} contact steps "
        f"(prewired: {base['reached']}/{len(targets)}, {base['contacts']}); observed error "
        f"{summary['learn']['observed_error_first_deg']:.1f} -> {summary['learn']['observed_error_last_deg']:.1f} deg; "
        f"loop {summary['loop_hz']:.0f} Hz; wrote {out / 'summary.json'}"
    )
    return summary


def _pictures(out: Path, arm, blocked, cells, runs, baseline) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415

    from neuropilot_client.examples import arm as A  # noqa: PLC0415

    # the arm's swept path in the workspace
    fig, ax = plt.subplots(figsize=(6.5, 6.5))
    for x, y, r in arm.obstacles():
        ax.add_patch(plt.Circle((x, y), r, color="#c8553d", zorder=3))
    reach = sum(A.LINKS)
    ax.add_patch(plt.Circle((0, 0), reach, fill=False, ls=":", color="#999"))
    for run in runs:
        pts = np.array(run["path"]) if run["path"] else np.zeros((0, 3))
        every = max(1, len(pts) // 12)
        for q in pts[::every]:
            p = arm.link_points(q)
            ax.plot(p[:, 0], p[:, 1], color="#2e6fba", alpha=0.12, lw=2)
        if len(pts):
            tips = np.array([arm.link_points(q)[-1] for q in pts])
            ax.plot(tips[:, 0], tips[:, 1], color="#1b3a5c", lw=0.8)
    ax.set_aspect("equal")
    ax.set_xlim(-1.05, 1.05)
    ax.set_ylim(-1.05, 1.05)
    ax.set_title("MuJoCo arm driven by learned commands: swept links, tip paths, posts")
    fig.savefig(out / "arm.png", dpi=110, bbox_inches="tight")
    plt.close(fig)

    # the joint-space paths among the blocked cells
    fig = plt.figure(figsize=(7, 6.5))
    ax = fig.add_subplot(projection="3d")
    c = A.centres(cells)
    idx = np.argwhere(blocked)
    if len(idx):
        ax.scatter(
            [c[0][i] for i in idx[:, 0]], [c[1][j] for j in idx[:, 1]], [c[2][k] for k in idx[:, 2]],
            s=2, c="#c8553d", alpha=0.12, depthshade=False,
        )
    for run in runs:
        pts = np.array(run["path"])
        if len(pts):
            ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], color="#2e6fba", lw=1.2)
    for run in baseline:
        pts = np.array(run["path"])
        if len(pts):
            ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], color="#777", lw=0.6, alpha=0.6)
    ax.set_xlabel("q1 (rad)")
    ax.set_ylabel("q2 (rad)")
    ax.set_zlabel("q3 (rad)")
    ax.set_title("joint-space paths (blue: learned, grey: prewired) among blocked cells")
    fig.savefig(out / "joint_path.png", dpi=110, bbox_inches="tight")
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m neuropilot_client.examples.mujoco_arm", description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, help="directory for summary.json, arm.png, joint_path.png")
    ap.add_argument("--server", help="address of a running neuropilot serve (default: start one)")
    ap.add_argument("--neuropilot", help="the neuropilot binary (default: $NEUROPILOT_BIN, then PATH)")
    ap.add_argument("--targets", type=int, default=20, help="targets to drive to (default 20)")
    ap.add_argument("--samples", type=int, default=FULL_SAMPLES, help=f"babbling samples (default {FULL_SAMPLES})")
    ap.add_argument("--cells", type=int, default=32, help="lattice cells per joint (default 32)")
    ap.add_argument("--speed", type=float, default=1.0, help="cruise speed, rad/s in the assumed model (default 1)")
    ap.add_argument("--substeps", type=int, default=5, help="MuJoCo steps of 2 ms per plant step (default 5)")
    ap.add_argument("--max-steps", type=int, default=20000, help="plant steps per drive at most")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    if args.targets < 1 or args.samples < 1 or args.cells < 4:
        ap.error("--targets and --samples must be positive, --cells at least 4")
    run(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
