#!/usr/bin/env bash
# Everything behind docs/RESULTS.md and the default bundle, from scratch (2-core CPU machine):
#   scripts/results.sh [DATA] [RUNS] [STEPS]
# 1. the synthetic dataset and its cut maps, 2. the three variants (cpu preset, trained side by side),
# 3. evaluation on the test sequences, renders, the results table, 4. the default bundle (fp32 + int8).
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${1:-data/synth}
RUNS=${2:-runs}
STEPS=${3:-450}
DRAPE=.venv/bin/drape
EVERY=${EVERY:-10}  # every 10th test frame (consecutive 60 fps frames are nearly identical)
[ -f "$DATA/summary.json" ] || $DRAPE synth --all --out "$DATA" --png-dir docs/img
$DRAPE cutmap --data "$DATA" --png-dir docs/img
mkdir -p "$RUNS"
# two passes, as the committed results were made: 450 steps, then resumed to 750 (the cosine schedule
# restarts over the new total)
for total in "$STEPS" 750; do
  for v in hybrid deform-only no-cutmap; do
    $DRAPE train --preset cpu --data "$DATA" --out "$RUNS/$v" --variant "$v" --threads 1 --quiet --resume --steps "$total" \
      >> "$RUNS/$v.log" 2>&1 &
  done
  wait
done
for v in hybrid deform-only no-cutmap; do
  $DRAPE eval "$RUNS/$v" --data "$DATA" --json "$RUNS/$v/eval.json" --every "$EVERY" --threads 1 --quiet &
done
wait
.venv/bin/python -m models.results --eval hybrid="$RUNS/hybrid/eval.json" --eval deform-only="$RUNS/deform-only/eval.json" \
  --eval no-cutmap="$RUNS/no-cutmap/eval.json" --json docs/results/synthetic.json --table docs/results/table.md
.venv/bin/python -m models.render --runs hybrid="$RUNS/hybrid" deform-only="$RUNS/deform-only" no-cutmap="$RUNS/no-cutmap" \
  --data "$DATA" --out docs/img/variants
$DRAPE export "$RUNS/hybrid" --data "$DATA" --out models/bundles/default --int8 --eval "$RUNS/hybrid/eval.json" --force
