#!/usr/bin/env bash
# Vendor three.js into the service's static files (the viewer loads nothing from the network at run time).
# Reproducible: the same pinned npm version gives the same files (their sha256 are in VERSION).
#   scripts/vendor-three.sh            # the pinned version
#   THREE_VERSION=0.188.0 scripts/vendor-three.sh   # an upgrade (then re-run tests/test_viewer.py)
set -euo pipefail

THREE_VERSION="${THREE_VERSION:-0.187.0}"
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
DEST="$ROOT/service/static/viewer/vendor/three"
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT

cd "$WORK"
npm pack --silent "three@$THREE_VERSION" >/dev/null
tar xzf "three-$THREE_VERSION.tgz"
mkdir -p "$DEST"
rm -f "$DEST"/*
# three.module.js imports ./three.core.js; OrbitControls.js imports 'three' (an import map in index.html)
cp package/build/three.module.js package/build/three.core.js "$DEST/"
cp package/examples/jsm/controls/OrbitControls.js "$DEST/"
cp package/LICENSE "$DEST/LICENSE"
{
  echo "three $THREE_VERSION (npm), MIT licence (LICENSE beside this file)"
  echo "vendored by scripts/vendor-three.sh from package/build/ and package/examples/jsm/controls/"
  (cd "$DEST" && sha256sum three.module.js three.core.js OrbitControls.js LICENSE)
} > "$DEST/VERSION"
echo "three $THREE_VERSION -> $DEST"
