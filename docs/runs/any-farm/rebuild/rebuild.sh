#!/usr/bin/env bash
# The any-farm chain from nothing: the wild base set trained by one config, the
# held-out farms drawn, the base fitted to adaptation farm 3104 with LABELS labelled
# images (50 unless set) and no hand-matched pairs, and scored on heldout farm 3100
# (then zero-shot, and on 3104 for the margins). Run from a directory of its own:
# WORK=/somewhere [LABELS=N] rebuild.sh (farms/ and runs/ go there). About 2 h 30 min
# on 2 cores with every farm to draw; run nothing beside the training.
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../../../.." && pwd)
source "$ROOT/.nqr-env"
cd "${WORK:?set WORK to a directory for farms/ and runs/}"
T="$ROOT/scripts/nqr-train"
NT="$ROOT/target/release/nqr-tools"   # cargo build --release -p nqr-tools
LABELS=${LABELS:-50}
A=adapt$LABELS-3104
stamp() { echo "=== $(date -u +%H:%M:%S) $*"; }

stamp base  # wild farms 21 and 22 are drawn first (into farms/)
$T train --config "$ROOT/python-train/configs/wild.yaml" --out runs/wild-base --farms farms \
  --only box,vertex_S,vertex_G,matching,seeds --quiet
stamp farms  # a farm already drawn is kept, as the training does (the draw is fixed by its seed)
drawn() { [ -e "farms/$1/summary.json" ]; }
drawn heldout-3104 || $T sim --preset heldout --growers 100 --seed 3104 --captures 1 \
  --set full_bench_share=1.0 --set robots_seed=3100 --out farms/heldout-3104
drawn heldout-3100 || $T sim --preset heldout --growers 100 --seed 3100 --captures 1 \
  --set full_bench_share=1.0 --out farms/heldout-3100
stamp export  # the plant and seed-count networks are the committed ones
rm -rf runs/wild-base/models && cp -r "$ROOT/models" runs/wild-base/models
$T export --checkpoints runs/wild-base --out runs/wild-base/models --merge
stamp adapt
$T adapt --data farms/heldout-3104 --base runs/wild-base --models runs/wild-base/models \
  --labels "$LABELS" --rounds 6 --pairs-from seed-plant --out runs/$A --quiet
score() {  # score FARM MODELS NAME
  stamp "eval $1 $3"
  $NT eval --data farms/$1 --models "$2" --plant-cover soil-contrast --min-aligned 0 \
    --json runs/eval-$3-$1.json > /dev/null
}
score heldout-3100 runs/$A $A
score heldout-3100 runs/wild-base/models wild-base
score heldout-3104 runs/$A $A
stamp done
