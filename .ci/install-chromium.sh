#!/bin/sh
# Installs Debian's chromium for the headless dashboard test (tests/telemetry.rs); .ci/run calls it.
set -eu
if [ -x /usr/bin/chromium ]; then exit 0; fi
apt-get update
DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends chromium
