#!/usr/bin/env bash
# Creates a venv, installs the pinned numpy + safetensors, builds the binary and checks that
# weights files written by `neuropilot learn` load in numpy (tests/test_weights.py).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
venv="${NEUROPILOT_VENV:-$here/.venv}"
python="${PYTHON:-python3}"
if [ ! -x "$venv/bin/python" ]; then
  "$python" -m venv "$venv"
fi
"$venv/bin/pip" install --quiet --disable-pip-version-check -r "$here/requirements-weights.txt"
if [ -z "${NEUROPILOT_BIN:-}" ]; then
  (cd "$repo" && cargo build --quiet --bin neuropilot)
  export NEUROPILOT_BIN="$repo/target/debug/neuropilot"
fi
cd "$here"
exec "$venv/bin/python" -m pytest -q tests/test_weights.py "$@"
