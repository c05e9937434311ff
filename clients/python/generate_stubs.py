#!/usr/bin/env python3
"""Regenerates the gRPC stubs that ship inside the package, from this checkout's proto files.

    python clients/python/generate_stubs.py                 # into neuropilot_client/_proto/
    python clients/python/generate_stubs.py --out DIR       # into DIR (check_stubs.sh diffs it)

Needs grpcio-tools (requirements-dev.txt); the installed package does not: it imports the
committed modules. The generated tree mirrors the proto package, ``neuropilot/v1/``, with an
``__init__.py`` in every directory. protoc writes absolute imports between generated modules
(``from neuropilot.v1 import controller_pb2``), which only resolve with the output directory on
``sys.path``; they are rewritten to relative ones so the stubs work as a subpackage of
``neuropilot_client``.
"""

from __future__ import annotations

import argparse
import re
import shutil
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "neuropilot_client" / "_proto"
DEFAULT_PROTO_ROOT = HERE.parent.parent / "proto"
PROTOS = ["neuropilot/v1/controller.proto"]

INIT_DOC = {
    ".": '"""Generated gRPC stubs of the neuropilot service (generate_stubs.py). Do not edit."""\n',
}
# `from neuropilot.v1 import controller_pb2 as ...` -> `from . import controller_pb2 as ...`
ABSOLUTE_IMPORT = re.compile(r"^from neuropilot\.v1 import (\w+_pb2) as ", re.MULTILINE)


def generate(out: Path = DEFAULT_OUT, proto_root: Path = DEFAULT_PROTO_ROOT) -> Path:
    """Writes the stubs for ``PROTOS`` under ``out`` (replacing what is there); returns ``out``."""
    import grpc_tools
    from grpc_tools import protoc

    proto_root = proto_root.resolve()
    include = Path(grpc_tools.__file__).resolve().parent / "_proto"
    with tempfile.TemporaryDirectory() as tmp:
        rc = protoc.main(
            [
                "grpc_tools.protoc",
                f"-I{proto_root}",
                f"-I{include}",
                f"--python_out={tmp}",
                f"--grpc_python_out={tmp}",
                *PROTOS,
            ]
        )
        if rc != 0:
            raise RuntimeError(f"grpc_tools.protoc failed on {PROTOS} under {proto_root} (exit {rc})")
        tmp_root = Path(tmp)
        for path in sorted(tmp_root.rglob("*_pb2_grpc.py")):
            text = path.read_text()
            fixed, n = ABSOLUTE_IMPORT.subn(r"from . import \1 as ", text)
            if n == 0:
                raise RuntimeError(f"{path.name}: no `from neuropilot.v1 import ..._pb2` line to rewrite")
            path.write_text(fixed)
        for d in [tmp_root, *sorted(p for p in tmp_root.rglob("*") if p.is_dir())]:
            (d / "__init__.py").write_text(INIT_DOC.get(d.relative_to(tmp_root).as_posix(), ""))
        if out.exists() and any(out.iterdir()):
            marker = out / "__init__.py"
            if not marker.is_file() or marker.read_text() != INIT_DOC["."]:
                raise RuntimeError(f"{out} is not empty and holds no generated stubs: not replacing it")
            shutil.rmtree(out)
        elif out.exists():
            out.rmdir()
        shutil.copytree(tmp_root, out)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output directory (replaced)")
    ap.add_argument("--proto-root", type=Path, default=DEFAULT_PROTO_ROOT, help="the -I of protoc")
    args = ap.parse_args(argv)
    print(generate(args.out, args.proto_root))
    return 0


if __name__ == "__main__":
    sys.exit(main())
