"""Weights files written by `neuropilot learn` load in numpy through safetensors.

Runs the real binary (``NEUROPILOT_BIN``, default ``target/debug/neuropilot`` of this checkout),
loads the file with ``safetensors.numpy.load_file``, checks shapes and metadata, and recomputes
the CRC-32 checksum documented in ``src/weights.rs``.
"""

import json
import os
import struct
import subprocess
import zlib
from pathlib import Path

import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file

REPO = Path(__file__).resolve().parents[3]
BIN = os.environ.get("NEUROPILOT_BIN", str(REPO / "target" / "debug" / "neuropilot"))


def learn(tmp_path, plant, cells, samples=300):
    out = tmp_path / f"{plant}.safetensors"
    run = subprocess.run(
        [BIN, "learn", "--plant", plant, "--cells", ",".join(map(str, cells)),
         "--samples", str(samples), "--seed", "7", "--out", str(out)],
        check=True, capture_output=True, text=True,
    )
    return out, json.loads(run.stdout)


def netstring(b: bytes) -> bytes:
    return f"{len(b)}:".encode() + b + b","


def crc(path: Path) -> str:
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + n])
    meta = header.pop("__metadata__")
    meta.pop("checksum")
    acc = b""
    for k in sorted(meta):
        acc += netstring(k.encode()) + netstring(meta[k].encode())
    for name in sorted(header):
        acc += netstring(name.encode())
        for field in ("dtype", "shape", "data_offsets"):
            acc += netstring(json.dumps(header[name][field], separators=(",", ":")).encode())
    acc += raw[8 + n:]
    return f"crc32:{zlib.crc32(acc):08x}"


def test_rotation_weights_load_in_numpy(tmp_path):
    out, summary = learn(tmp_path, "rotation", (12, 12))
    t = load_file(str(out))
    ids, m = summary["connection_ids"], summary["controls"]
    assert set(t) == {"commands", "mass"}
    assert t["commands"].shape == (ids, m) == (12 * 12 * 4, 4)
    assert t["commands"].dtype == np.float64
    assert t["mass"].shape == (ids,)
    assert np.isfinite(t["commands"]).all()
    assert np.abs(t["commands"]).max() > 0
    with safe_open(str(out), "np") as f:
        meta = f.metadata()
    assert meta["format"] == "neuropilot-weights" and meta["format_version"] == "1"
    assert json.loads(meta["cells"]) == [12, 12]
    assert int(meta["samples"]) == 300 and int(meta["seed"]) == 7
    assert meta["checksum"] == crc(out)


def test_linear_weights_shape(tmp_path):
    out, summary = learn(tmp_path, "linear", (6, 9), samples=200)
    t = load_file(str(out))
    assert t["commands"].shape == (summary["connection_ids"], 4)
    with safe_open(str(out), "np") as f:
        assert f.metadata()["checksum"] == crc(out)
