"""Worlds from map files: Moving AI ``.map`` files and ROS map_server maps (YAML + PGM).

Both return a ``neuropilot.v1.WorldSpec`` with an occupancy grid and ``cells`` left empty, so the
service lays one neuron per grid cell and keeps the map's connectivity. Axis 0 is x (the image or
file column), axis 1 is y, one byte per cell with axis 0 varying fastest, nonzero = blocked.
"""

from __future__ import annotations

from pathlib import Path

import yaml


def _spec(pb2, width: int, height: int, blocked, lower, upper):
    return pb2.WorldSpec(
        lower=list(lower),
        upper=list(upper),
        occupancy=pb2.OccupancyGrid(shape=[width, height], occupied=bytes(blocked)),
    )


def read_movingai(path) -> tuple[int, int, list[int]]:
    """Parses a Moving AI ``.map``: ``(width, height, blocked)``, ``blocked[y * width + x]`` for
    the file's row y and column x (``.``, ``G``, ``S`` free; ``@``, ``O``, ``T``, ``W`` blocked)."""
    text = Path(path).read_text().splitlines()
    header: dict[str, str] = {}
    rows = iter(text)
    for line in rows:
        words = line.split()
        if not words:
            continue
        if words[0] == "map":
            break
        if len(words) >= 2:
            header[words[0]] = words[1]
    try:
        width, height = int(header["width"]), int(header["height"])
    except (KeyError, ValueError) as e:
        raise ValueError(f"{path}: missing or bad width/height") from e
    blocked: list[int] = []
    for line in rows:
        line = line.rstrip("\r")
        if not line and len(blocked) == width * height:
            continue
        if len(line) != width:
            raise ValueError(f"{path}: a row has {len(line)} characters, width is {width}")
        for ch in line:
            if ch in ".GS":
                blocked.append(0)
            elif ch in "@OTW":
                blocked.append(1)
            else:
                raise ValueError(f"{path}: unknown terrain {ch!r}")
    if len(blocked) != width * height:
        raise ValueError(f"{path}: {len(blocked) // max(width, 1)} rows, height is {height}")
    return width, height, blocked


def world_from_movingai(path, pb2=None):
    """A Moving AI map as a world at its own resolution: box ``[0, W] x [0, H]``, cell ``(x, y)``
    of the file covering ``[x, x+1] x [y, y+1]`` (a scenario's cell centre is
    ``(x + 0.5, y + 0.5)``)."""
    if pb2 is None:
        from ._proto.neuropilot.v1 import controller_pb2 as pb2
    width, height, blocked = read_movingai(path)
    return _spec(pb2, width, height, blocked, (0.0, 0.0), (float(width), float(height)))


def _read_pgm(path: Path) -> tuple[int, int, int, list[int]]:
    data = path.read_bytes()
    tokens: list[bytes] = []
    pos = 0
    # header: magic, width, height, maxval, with comments
    while len(tokens) < 4:
        while pos < len(data) and data[pos : pos + 1].isspace():
            pos += 1
        if data[pos : pos + 1] == b"#":
            while pos < len(data) and data[pos : pos + 1] != b"\n":
                pos += 1
            continue
        start = pos
        while pos < len(data) and not data[pos : pos + 1].isspace():
            pos += 1
        tokens.append(data[start:pos])
    magic, width, height, maxval = tokens[0], int(tokens[1]), int(tokens[2]), int(tokens[3])
    n = width * height
    if magic == b"P5":
        body = data[pos + 1 :]
        if maxval > 255:
            pixels = [body[2 * i] << 8 | body[2 * i + 1] for i in range(n)]
        else:
            pixels = list(body[:n])
    elif magic == b"P2":
        pixels = [int(t) for t in data[pos:].split()[:n]]
    else:
        raise ValueError(f"{path}: not a PGM image (P2 or P5)")
    if len(pixels) != n:
        raise ValueError(f"{path}: the pixel data is truncated")
    return width, height, maxval, pixels


def world_from_ros(yaml_path, pb2=None):
    """A ROS map_server map as a world over the box it covers (``origin`` to ``origin + size *
    resolution``). A cell is free when its occupancy probability is below ``free_thresh``;
    occupied and unknown cells are blocked. Image row 0 is the top (the largest y)."""
    if pb2 is None:
        from ._proto.neuropilot.v1 import controller_pb2 as pb2
    yaml_path = Path(yaml_path)
    meta = yaml.safe_load(yaml_path.read_text())
    resolution = float(meta["resolution"])
    origin = [float(v) for v in meta["origin"]]
    if resolution <= 0:
        raise ValueError(f"{yaml_path}: resolution {resolution} is not positive")
    if len(origin) != 3 or origin[2] != 0.0:
        raise ValueError(f"{yaml_path}: origin must be [x, y, 0] (rotated maps are not supported)")
    negate = bool(meta.get("negate", 0))
    free_thresh = float(meta.get("free_thresh", 0.196))
    raw = meta.get("mode", "trinary") == "raw"
    width, height, maxval, pixels = _read_pgm(yaml_path.parent / meta["image"])
    blocked = [0] * (width * height)
    for row in range(height):
        y = height - 1 - row
        for x in range(width):
            v = pixels[row * width + x]
            if raw:
                free = v < 100.0 * free_thresh
            else:
                p = v / maxval if negate else 1.0 - v / maxval
                free = p < free_thresh
            blocked[y * width + x] = 0 if free else 1
    lower = (origin[0], origin[1])
    upper = (origin[0] + width * resolution, origin[1] + height * resolution)
    return _spec(pb2, width, height, blocked, lower, upper)
