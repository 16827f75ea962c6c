#!/usr/bin/env bash
# make docker-test: the image built and run for real, on loopback only.
#
# 1. a private Docker daemon: its own data-root, exec-root and socket under a temp folder, started
#    with --bridge=none --iptables=false (no docker0 bridge, no NAT rules; nothing on Docker's
#    private addresses); every build and container uses the host network;
# 2. a base image from Debian packages (no registry is reachable here): `mmdebstrap bookworm`
#    (Python 3.11) + `docker import`, cached in .cache/docker/ (DRAPE_REBUILD_BASE=1 remakes it);
#    and a small nginx image on that base for the compose test;
# 3. tests/test_docker.py: builds docker/Dockerfile on that base, runs it, checks health, the golden
#    response over binary HTTP, SIGTERM during a request, then docker/compose.yaml +
#    docker/compose.test.yaml (two replicas on two loopback ports behind nginx);
# 4. stops everything it started and removes the temp folder (the trap below).
#
# Needs root (dockerd).  Packages: scripts/install-system-deps.sh docker.io mmdebstrap (make does).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
PY=${PY:-$ROOT/.venv/bin/python}
DOCKER=/usr/bin/docker          # docker.io's client, the same version as its daemon
CACHE=$ROOT/.cache/docker
mkdir -p "$CACHE"
WORK=$(mktemp -d /tmp/drape-docker.XXXXXX)
chmod 755 "$WORK"
export DOCKER_HOST=unix://$WORK/docker.sock
DOCKERD_PID=

log() { printf '[docker-test %s] %s\n' "$(date +%T)" "$*" >&2; }

cleanup() {
  local rc=$?
  set +e
  if [ -n "$DOCKERD_PID" ] && kill -0 "$DOCKERD_PID" 2>/dev/null; then
    ids=$("$DOCKER" ps -aq 2>/dev/null)
    [ -n "$ids" ] && "$DOCKER" rm -f $ids >/dev/null 2>&1
    kill -TERM "$DOCKERD_PID"
    for _ in $(seq 60); do kill -0 "$DOCKERD_PID" 2>/dev/null || break; sleep 0.5; done
    kill -0 "$DOCKERD_PID" 2>/dev/null && kill -KILL "$DOCKERD_PID"
  fi
  # overlay mounts left by an unclean stop, then the folder
  grep -o " $WORK[^ ]*" /proc/mounts | sort -r | while read -r m; do umount -l "$m"; done
  rm -rf "$WORK"
  log "cleaned up (exit $rc)"
  exit $rc
}
trap cleanup EXIT INT TERM

[ "$(id -u)" -eq 0 ] || { echo "docker-test: dockerd needs root" >&2; exit 1; }

log "starting a private dockerd (bridge none, no iptables) at $DOCKER_HOST"
/usr/sbin/dockerd --data-root "$WORK/data" --exec-root "$WORK/exec" --pidfile "$WORK/dockerd.pid" \
  --host "$DOCKER_HOST" --bridge=none --iptables=false --ip-masq=false --userland-proxy=false \
  --storage-driver=overlay2 >"$WORK/dockerd.log" 2>&1 &
DOCKERD_PID=$!
for _ in $(seq 120); do "$DOCKER" info >/dev/null 2>&1 && break; sleep 0.5; done
"$DOCKER" info >/dev/null 2>&1 || { tail -30 "$WORK/dockerd.log" >&2; exit 1; }
log "dockerd $("$DOCKER" version -f '{{.Server.Version}}') up; networks: $("$DOCKER" network ls --format '{{.Name}}' | tr '\n' ' ')"

BASE=drape-base:bookworm
TAR=$CACHE/bookworm-python3.tar
if [ ! -s "$TAR" ] || [ "${DRAPE_REBUILD_BASE:-0}" = 1 ]; then
  log "mmdebstrap bookworm (python3, python3-venv, ca-certificates) -> $TAR"
  t0=$(date +%s)
  mmdebstrap --quiet --variant=minbase --include=python3,python3-venv,ca-certificates \
    bookworm "$CACHE/partial.tar" && mv "$CACHE/partial.tar" "$TAR"  # the .tar name tells mmdebstrap the format
  log "base rootfs made in $(( $(date +%s) - t0 )) s"
fi
"$DOCKER" import -c 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' -c 'ENV LANG=C.UTF-8' \
  "$TAR" drape-base-raw:bookworm >/dev/null
# This machine's CA bundle goes into the local base: PyPI may be reached through a TLS-inspecting
# proxy whose CA only the host trusts (pip in the image would fail with CERTIFICATE_VERIFY_FAILED).
mkdir -p "$WORK/base"
cp /etc/ssl/certs/ca-certificates.crt "$WORK/base/"
"$DOCKER" build -q --network host -t "$BASE" -f - "$WORK/base" >/dev/null <<'DOCKERFILE'
FROM drape-base-raw:bookworm
COPY ca-certificates.crt /etc/ssl/certs/ca-certificates.crt
ENV PIP_CERT=/etc/ssl/certs/ca-certificates.crt SSL_CERT_FILE=/etc/ssl/certs/ca-certificates.crt
DOCKERFILE
log "base image $BASE: $("$DOCKER" image inspect -f '{{.Size}}' "$BASE") bytes"

# Debian's nginx on the same base, for the compose test (the official nginx image is not reachable).
NGINX=drape-test-nginx:latest
"$DOCKER" build -q --network host -t "$NGINX" - >/dev/null <<DOCKERFILE
FROM $BASE
RUN apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends nginx \
 && rm -rf /var/lib/apt/lists/*
STOPSIGNAL SIGQUIT
CMD ["nginx", "-e", "stderr", "-g", "daemon off;"]
DOCKERFILE
log "nginx image $NGINX built"

export DRAPE_DOCKER_TEST=1 DRAPE_DOCKER_CLI=$DOCKER DRAPE_DOCKER_BASE=$BASE DRAPE_DOCKER_NGINX=$NGINX \
  DRAPE_DOCKER_WORK=$WORK DRAPE_DOCKER_REPORT=$CACHE/report.json
"$PY" -m pytest -q -s tests/test_docker.py
log "report: $CACHE/report.json"
cat "$CACHE/report.json"
