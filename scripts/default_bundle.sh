#!/usr/bin/env bash
# The default bundle of issue 9, end to end and resumable (2-core CPU; DEVICE=cuda on a GPU):
#
#   scripts/default_bundle.sh [STEPS]            # default 3200 (the realtime preset's bundle)
#
# 1. the scans from the committed archive (drape synth --rebuild; no simulator) and the cut maps,
#    unless DATA already holds them;
# 2. hybrid and deform-only trained side by side (PRESET, one thread each), each resumable:
#    run it again and it continues; a run folder that is missing starts from the committed weights
#    in models/checkpoints/<variant>/ when they are there and were trained with PRESET (Adam's
#    moments start afresh);
# 3. each run exported to RUNS/<variant>/bundle (+ the graph rewrites), scored by `drape eval --bundle`
#    on the test split -- the service's engine, selection and point count -- and today's default
#    bundle on the same frames, as the baseline;
# 4. the table (docs/results/served.json, docs/results/table_served.md) and renders of the hard classes
#    (docs/img/served/);
# 5. with INSTALL=1: the hybrid's bundle (fp32 + int8) replaces models/bundles/default, its weights,
#    config, log and curves (and deform-only's) go to models/checkpoints/<variant>/, the golden
#    files are regenerated.
#
# Environment: PRESET (realtime), DATA (data/synth), RUNS (runs), EVERY (every n-th test frame
# scored, default 3), DEVICE (cpu), INSTALL (0), GENERATED (the hybrid bundle's `drape export
# --generated`, default floor_dress=24576: docs/PERFORMANCE.md round 7; empty for the checkpoint's).
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${1:-3200}
PRESET=${PRESET:-realtime}
DATA=${DATA:-data/synth}
RUNS=${RUNS:-runs}
EVERY=${EVERY:-3}
DEVICE=${DEVICE:-cpu}
PY=.venv/bin/python
DRAPE=.venv/bin/drape
VARIANTS=(hybrid deform-only)

if [ ! -f "$DATA/template.npz" ]; then
  $DRAPE synth --rebuild models/archive/default --out "$DATA" --jobs "$(nproc)"
fi
for g in "$DATA"/*/garment.json; do
  gd=$(dirname "$g")
  [ -f "$gd/cut_map.npz" ] || $DRAPE cutmap --data "$DATA" --garment "$(basename "$gd")"
done

mkdir -p "$RUNS"
for v in "${VARIANTS[@]}"; do
  if [ ! -e "$RUNS/$v" ] && [ -f "models/checkpoints/$v/weights.pt" ] && \
     $PY -c "import json, sys; sys.exit(json.load(open('models/checkpoints/$v/config.json'))['config']['preset'] != '$PRESET')"; then
    mkdir -p "$RUNS/$v" && cp models/checkpoints/"$v"/* "$RUNS/$v/"
  fi
  resume=()
  if [ -f "$RUNS/$v/checkpoint.pt" ] || [ -f "$RUNS/$v/weights.pt" ]; then resume=(--resume); fi
  $DRAPE train --preset "$PRESET" --data "$DATA" --out "$RUNS/$v" --variant "$v" --threads 1 --device "$DEVICE" \
    --steps "$STEPS" --quiet "${resume[@]}" >> "$RUNS/$v.log" 2>&1 &
done
wait

evals=()
for v in "${VARIANTS[@]}"; do
  $DRAPE train --plot --out "$RUNS/$v"
  name=$([ "$v" = hybrid ] && echo default || echo "$v")
  gen=()
  if [ "$v" = hybrid ] && [ -n "${GENERATED-floor_dress=24576}" ]; then gen=(--generated "${GENERATED-floor_dress=24576}"); fi
  $DRAPE export "$RUNS/$v" --data "$DATA" --out "$RUNS/$v/bundle" --int8 --force --name "$name" "${gen[@]}"
  $PY -m export.rewrite "$RUNS/$v/bundle"
  $DRAPE eval --bundle "$RUNS/$v/bundle" --data "$DATA" --every "$EVERY" --json "$RUNS/$v/served.json" --quiet \
    --render "docs/img/served/$v"
  evals+=(--eval "$v=$RUNS/$v/served.json")
done
$DRAPE eval --bundle models/bundles/default --data "$DATA" --every "$EVERY" --json "$RUNS/previous.json" --quiet
$PY -m models.results "${evals[@]}" --eval "previous-bundle=$RUNS/previous.json" \
  --json docs/results/served.json --table docs/results/table_served.md

if [ "${INSTALL:-0}" = 1 ]; then
  rm -rf models/bundles/default
  cp -r "$RUNS/hybrid/bundle" models/bundles/default
  for v in "${VARIANTS[@]}"; do
    mkdir -p "models/checkpoints/$v"
    cp "$RUNS/$v"/{weights.pt,config.json,log.jsonl,training.png} "models/checkpoints/$v/"
  done
  DRAPE_REGEN_GOLDEN=1 $PY -m pytest -q tests/test_service_golden.py
fi
echo "scripts/default_bundle.sh: docs/results/table_served.md; bundles in $RUNS/*/bundle"
