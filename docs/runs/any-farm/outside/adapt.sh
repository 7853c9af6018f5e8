#!/usr/bin/env bash
# After run.sh: the wild base set adapted to outside farm 5000 the way a farm would, on its
# own rafts of other days (farm 5001: the same trays, crop and robots): 50 labelled images
# (25 seeding, 25 bench), no raft matched by hand, matching self-trained for six rounds from
# seed-plant pairs; scored on farm 5000, which adaptation never read.
# WORK=/somewhere adapt.sh (the directory run.sh ran in).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../../../.." && pwd)
source "$ROOT/.nqr-env"
cd "${WORK:?set WORK to the directory run.sh ran in}"
T="$ROOT/scripts/nqr-train"
NT="$ROOT/target/release/nqr-tools"
stamp() { echo "=== $(date -u +%H:%M:%S) $*"; }

LABELS=${LABELS:-50}
ROUNDS=${ROUNDS:-6}
OUT=runs/outside-$LABELS-r$ROUNDS
stamp "adapt $LABELS labels, $ROUNDS rounds"
$T adapt --data farms/outside-5001 --base "$ROOT/models-wild/checkpoints" --models "$ROOT/models-wild" \
  --labels "$LABELS" --rounds "$ROUNDS" --pairs-from seed-plant --out "$OUT" --quiet > "$OUT.log"
stamp eval
$NT eval --data farms/outside-5000 --models "$OUT" --plant-cover soil-contrast --min-aligned 0 \
  --json runs/eval-outside-$LABELS-r$ROUNDS-outside-5000.json > /dev/null
stamp done
