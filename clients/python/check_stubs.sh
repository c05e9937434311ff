#!/usr/bin/env bash
# CI check: the stubs committed in neuropilot_client/_proto/ are what generate_stubs.py makes
# from proto/ now. Regenerates them into a temporary directory and diffs; exits non-zero on any
# difference (then run `python clients/python/generate_stubs.py` and commit the result).
# PYTHON: an interpreter with the pinned grpcio-tools of requirements-dev.txt (default python3).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
python="${PYTHON:-python3}"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
"$python" "$here/generate_stubs.py" --out "$tmp/_proto" >/dev/null
if ! diff -r -u -x __pycache__ "$tmp/_proto" "$here/neuropilot_client/_proto"; then
  echo "check_stubs: neuropilot_client/_proto/ is stale; regenerate with: python clients/python/generate_stubs.py" >&2
  exit 1
fi
echo "check_stubs: neuropilot_client/_proto/ matches proto/"
