#!/usr/bin/env bash
# Install the Debian packages the test suite needs, when they are missing (idempotent: a machine
# that has them all runs no apt command at all).  Called by `make test`; `make docker-test` passes
# the extra packages it needs as arguments:
#
#     scripts/install-system-deps.sh                       # the PACKAGES list below
#     scripts/install-system-deps.sh docker.io mmdebstrap  # that list plus these
#
# Runs as root, or through sudo otherwise.  `apt-get update` runs only when a missing package has
# no install candidate in the package lists (or the first install attempt fails on stale lists).
# Services that a package would start at install time (nginx on port 80, dockerd with its bridge
# network) are kept from starting: the tests start their own, on loopback only.
set -euo pipefail

# One package a line; add new ones at the end.
PACKAGES=(
  nginx           # tests/test_deploy.py: the load balancer in front of two replicas
  docker-compose  # tests/test_deploy.py: `docker-compose config` validates docker/compose*.yaml
  chromium        # tests/test_viewer.py: the viewer in headless Chromium (WebGL on SwiftShader)
  chromium-driver # tests/test_viewer.py: chromedriver, driven by selenium
)

PACKAGES+=("$@")

installed() { dpkg-query -W -f='${Status}' "$1" 2>/dev/null | grep -q "install ok installed"; }

missing=()
for p in "${PACKAGES[@]}"; do
  installed "$p" || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0

SUDO=()
if [ "$(id -u)" -ne 0 ]; then
  command -v sudo >/dev/null || { echo "install-system-deps: not root and no sudo; install: ${missing[*]}" >&2; exit 1; }
  SUDO=(sudo)
fi
echo "install-system-deps: installing ${missing[*]}" >&2

# No service starts during the install (policy-rc.d 101 = "action forbidden"); ours is removed after.
policy=/usr/sbin/policy-rc.d
if [ ! -e "$policy" ]; then
  "${SUDO[@]}" sh -c "printf '#!/bin/sh\nexit 101\n' > $policy && chmod 755 $policy"
  trap '"${SUDO[@]}" rm -f "$policy"' EXIT
fi

apt() { "${SUDO[@]}" env DEBIAN_FRONTEND=noninteractive apt-get "$@"; }
install() { apt install -y --no-install-recommends "${missing[@]}"; }

need_update=0
for p in "${missing[@]}"; do
  apt-cache show "$p" >/dev/null 2>&1 || need_update=1
done
[ $need_update -eq 1 ] && apt update -q
install || { apt update -q && install; }
