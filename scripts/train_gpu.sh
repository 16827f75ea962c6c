#!/usr/bin/env bash
# The default model's training on a CUDA machine, in one go: rebuild the scans from the committed
# archive (no cloth simulator needed), compute the cut maps, train with bf16 autocast on the GPU,
# and draw the curves.  The CPU path (drape train --preset cpu ...) does not need any of this.
#
#   scripts/train_gpu.sh [RUN] [extra drape train arguments, e.g. --steps 20000 --variant deform-only]
#
# Environment: PY (default .venv/bin/python; it needs a CUDA build of torch 2.13: pip install
# torch==2.13.0 --index-url https://download.pytorch.org/whl/cu126 in that venv), DATA (default
# data/synth), ARCHIVE (default models/archive/default), PRESET (default cpu: the model that is
# served; paper for the reference-sized one), JOBS (rebuild processes, default: all CPUs).
# Resumable: run it again with the same RUN and it continues from RUN/checkpoint.pt.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
DATA=${DATA:-data/synth}
ARCHIVE=${ARCHIVE:-models/archive/default}
PRESET=${PRESET:-cpu}
RUN=${1:-runs/hybrid-gpu}
shift || true
JOBS=${JOBS:-$(nproc)}

"$PY" -c 'import torch, sys; sys.exit(0 if torch.cuda.is_available() else
          "scripts/train_gpu.sh: torch sees no CUDA device (torch %s); install a CUDA build" % torch.__version__)'
if [ ! -f "$DATA/template.npz" ]; then
  "$PY" -m drape.cli synth --rebuild "$ARCHIVE" --out "$DATA" --jobs "$JOBS"
fi
if ! ls "$DATA"/*/cut_map.npz >/dev/null 2>&1; then
  "$PY" -m drape.cli cutmap --data "$DATA"
fi
resume=()
if [ -f "$RUN/checkpoint.pt" ] || [ -f "$RUN/weights.pt" ]; then resume=(--resume); fi
# bf16 autocast on the GPU; the loader's workers feed it (numpy work, one thread each)
"$PY" -m drape.cli train --preset "$PRESET" --data "$DATA" --out "$RUN" --device cuda --autocast bf16 \
    --set train.num_workers=4 "${resume[@]}" "$@"
"$PY" -m drape.cli train --plot --out "$RUN"
echo "scripts/train_gpu.sh: $RUN/checkpoint.pt (resume), $RUN/weights.pt (commit), $RUN/training.png"
