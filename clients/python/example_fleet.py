"""Example: a fleet of four robots swapping corners of an open map, each a session, all ticking
once per round over their own ``StreamControl`` streams; the client only integrates the
controls (a holonomic plant, ``q' = u``). The robots see each other as moving obstacles
(``ControllerSpec.fleet``, ``PlantSpec.radius``); the map is sent once, the other robots name
its world (``world_ref``). Prints the closest any two came, less the sum of their radii.

    python example_fleet.py --addr 127.0.0.1:50051
"""

from __future__ import annotations

import argparse
import itertools
import math
import queue

from neuropilot_client import Client, pb2

RADIUS = 1.5


def requests(inbox: queue.Queue):
    """A stream's requests, as the loop below puts them (None ends it)."""
    while (r := inbox.get()) is not None:
        yield r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--addr", default="127.0.0.1:50051")
    args = ap.parse_args()
    world = pb2.WorldSpec(lower=[0, 0], upper=[64, 64], cells=[64, 64])
    plant = pb2.PlantSpec(linear=pb2.LinearPlant(controls=2, f=[1, 0, 0, 1]), radius=RADIUS)
    fleet = pb2.ControllerSpec(fleet="example-fleet")
    starts = [[8.5, 8.5], [55.5, 55.5], [8.5, 55.5], [55.5, 8.5]]
    targets = [[55.5, 55.5], [8.5, 8.5], [55.5, 8.5], [8.5, 55.5]]
    with Client(args.addr) as client:
        first = client.create_session(world, plant, fleet)
        robots = [first] + [client.create_session(plant=plant, controller=fleet, world_ref=first.world_id)
                            for _ in starts[1:]]
        inboxes = [queue.Queue() for _ in robots]
        replies = [client.stub.StreamControl(requests(box)) for box in inboxes]
        q, done, opened, seq = [list(s) for s in starts], [False] * len(robots), [False] * len(robots), 0
        gap = math.inf
        while not all(done):  # a round: every robot that has not arrived ticks once, then moves
            for i, robot in enumerate(robots):
                if done[i]:
                    continue
                # each stream's first request names its session and target
                inboxes[i].put(pb2.ControlRequest(
                    session_id="" if opened[i] else robot.session_id, seq=seq, state=q[i],
                    target=[] if opened[i] else targets[i]))
                opened[i], seq = True, seq + 1
                reply = next(replies[i])
                done[i] = reply.reached
                q[i] = [x + u / 3 for x, u in zip(q[i], reply.control)]  # dt = 1/3 s
                for a, b in itertools.combinations(q, 2):
                    gap = min(gap, math.dist(a, b) - 2 * RADIUS)
        for box in inboxes:
            box.put(None)
        for robot in robots:
            client.close(robot.session_id)
    print(f"all {len(robots)} reached; closest gap {gap:.2f} (negative = touching)")


if __name__ == "__main__":
    main()
