#!/usr/bin/env bash
# The Python client's tests: creates (or reuses) a venv, installs the pinned requirements-dev.txt,
# installs the package from this directory as a user would (a built wheel, not editable, afresh
# every run), checks the committed stubs against proto/, builds the server binary unless
# NEUROPILOT_BIN names one, and runs pytest from a scratch directory outside the source tree, so
# the tests can only import the installed package.
#   NEUROPILOT_BIN=path/to/neuropilot  NEUROPILOT_VENV=dir  PYTHON=python3.11  run_tests.sh [pytest args]
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
venv="${NEUROPILOT_VENV:-$here/.venv}"
python="${PYTHON:-python3}"
if [ ! -x "$venv/bin/python" ]; then
  "$python" -m venv "$venv"
fi
pip=("$venv/bin/python" -m pip --quiet --disable-pip-version-check)
"${pip[@]}" install -r "$here/requirements-dev.txt"
# setuptools builds in-tree: drop what an earlier build left, so the wheel holds only the sources
rm -rf "$here/build" "$here"/*.egg-info
"${pip[@]}" install --force-reinstall --no-deps "$here"
rm -rf "$here/build" "$here"/*.egg-info
PYTHON="$venv/bin/python" bash "$here/check_stubs.sh"
if [ -z "${NEUROPILOT_BIN:-}" ]; then
  (cd "$repo" && cargo build --quiet --bin neuropilot)
  # where cargo put it: the target directory honours CARGO_TARGET_DIR and cargo's config
  target="$(cd "$repo" && cargo metadata --format-version 1 --no-deps \
    | "$venv/bin/python" -c 'import json, sys; print(json.load(sys.stdin)["target_directory"])')"
  export NEUROPILOT_BIN="$target/debug/neuropilot"
fi
scratch="$(mktemp -d)"
trap 'rm -rf "$scratch"' EXIT
cd "$scratch"
"$venv/bin/python" -m pytest -q -p no:cacheprovider "$here/tests" "$@"
