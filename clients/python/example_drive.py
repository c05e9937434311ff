"""Example: drive the paper's rotation plant corner to corner in a closed loop over gRPC.

The client integrates the plant itself (RK4, ``RotationPlant.rk4``) and ``Client.drive`` streams
its states to ``StreamControl``; the server answers each state with the control vector. The path
is plotted with matplotlib. Needs the package installed (``pip install clients/python``) and
matplotlib.

    python example_drive.py --addr 127.0.0.1:50051 --out path.png
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from neuropilot_client import Client, RotationPlant, pb2


def drive(addr: str, cells: int = 32, start=(0.9, 0.9), target=(0.1, 0.1), max_steps: int = 5000):
    """Creates a session, runs the closed loop, closes the session; returns the run's record."""
    with Client(addr) as client:
        client.wait_ready(timeout=30)
        info = client.create_session(
            pb2.WorldSpec(lower=[0.0, 0.0], upper=[1.0, 1.0], cells=[cells, cells]),
            pb2.PlantSpec(rotation=pb2.RotationPlant(alpha_max=math.pi / 2)),
            pb2.ControllerSpec(commands=pb2.PREWIRED),
        )
        try:
            dt = 0.25 / cells  # a quarter of the lattice spacing per step at cruise speed 1
            run = client.drive(info.session_id, start, target, RotationPlant(math.pi / 2).rk4, dt, max_steps)
        finally:
            client.close(info.session_id)
    return {
        "session": info.session_id,
        "neurons": info.neurons,
        "steps": run.steps,
        "ticks": len(run.replies),
        "reached": run.reached,
        "stalled": run.stalled,
        "final_state": run.final_state,
        "final_distance": run.final_distance,
        "path": run.states,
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
