#!/usr/bin/env bash
# Creates a venv, installs the pinned requirements, generates the stubs from proto/, builds the
# server binary and runs the Python client's tests against a real `neuropilot serve`.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
venv="${NEUROPILOT_VENV:-$here/.venv}"
python="${PYTHON:-python3}"
if [ ! -x "$venv/bin/python" ]; then
  "$python" -m venv "$venv"
fi
"$venv/bin/pip" install --quiet --disable-pip-version-check -r "$here/requirements.txt"
(cd "$here" && "$venv/bin/python" -m neuropilot_client.generate >/dev/null)
if [ -z "${NEUROPILOT_BIN:-}" ]; then
  (cd "$repo" && cargo build --quiet --bin neuropilot)
  export NEUROPILOT_BIN="$repo/target/debug/neuropilot"
fi
cd "$here"
exec "$venv/bin/python" -m pytest -q tests "$@"
