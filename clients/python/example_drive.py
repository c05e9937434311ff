"""Example: drive the paper's rotation plant corner to corner in a closed loop over gRPC.

The client integrates the plant itself (RK4) and streams its states to ``StreamControl``; the
server answers each state with the control vector. The path is plotted with matplotlib.

    python example_drive.py --addr 127.0.0.1:50051 --out path.png
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import sys

import grpc

from neuropilot_client import RotationPlant, stubs

pb2, pb2_grpc = stubs()


def drive(addr: str, cells: int = 32, start=(0.9, 0.9), target=(0.1, 0.1), max_steps: int = 5000):
    """Creates a session, runs the closed loop, closes the session; returns the run's record."""
    channel = grpc.insecure_channel(addr)
    grpc.channel_ready_future(channel).result(timeout=30)
    stub = pb2_grpc.ControllerStub(channel)
    info = stub.CreateSession(
        pb2.CreateSessionRequest(
            world=pb2.WorldSpec(lower=[0.0, 0.0], upper=[1.0, 1.0], cells=[cells, cells]),
            plant=pb2.PlantSpec(rotation=pb2.RotationPlant(alpha_max=math.pi / 2)),
            controller=pb2.ControllerSpec(commands=pb2.PREWIRED),
        )
    )
    plant = RotationPlant(math.pi / 2)
    dt = 0.25 / cells  # a quarter of the lattice spacing per step at cruise speed 1
    path = [list(start)]
    replies = []
    # a request generator fed by the replies: one state out, one reply back, in order
    outbox: queue.Queue = queue.Queue()

    def requests():
        seq = 0
        while True:
            q = outbox.get()
            if q is None:
                return
            first = seq == 0
            yield pb2.ControlRequest(
                session_id=info.session_id if first else "",
                seq=seq,
                state=q,
                target=list(target) if first else [],
            )
            seq += 1

    outbox.put(list(start))
    stream = stub.StreamControl(requests())
    reached = False
    try:
        for reply in stream:
            replies.append(reply)
            if reply.reached:
                reached = True
                break
            if len(replies) >= max_steps:
                break
            q = plant.rk4(path[-1], list(reply.control), dt)
            path.append(q)
            outbox.put(q)
    finally:
        outbox.put(None)
        stream.cancel()
        stub.CloseSession(pb2.SessionRef(session_id=info.session_id))
        channel.close()
    return {
        "session": info.session_id,
        "neurons": info.neurons,
        "steps": len(replies),
        "reached": reached,
        "final_state": path[-1],
        "final_distance": replies[-1].distance_to_target if replies else None,
        "path": path,
    }


def plot(run, out: str, target=(0.1, 0.1)):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xs = [p[0] for p in run["path"]]
    ys = [p[1] for p in run["path"]]
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.add_patch(plt.Circle((0.5, 0.5), 0.5, fill=False, ls="--", color="grey", label="rotation region"))
    ax.plot(xs, ys, "-", lw=1.5, label="plant path")
    ax.plot([xs[0]], [ys[0]], "go", label="start")
    ax.plot([target[0]], [target[1]], "rx", ms=10, label="target")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_aspect("equal")
    ax.set_title(f"rotation plant, alpha_max = pi/2: {run['steps']} steps")
    ax.legend(loc="upper left", fontsize=8)
    fig.savefig(out, dpi=100)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--addr", default="127.0.0.1:50051")
    ap.add_argument("--cells", type=int, default=32)
    ap.add_argument("--out", default="rotation_path.png")
    args = ap.parse_args(argv)
    run = drive(args.addr, args.cells)
    plot(run, args.out)
    summary = {k: v for k, v in run.items() if k != "path"}
    summary["plot"] = args.out
    print(json.dumps(summary))
    return 0 if run["reached"] else 1


if __name__ == "__main__":
    sys.exit(main())
