#!/usr/bin/env bash
# After run.sh: outside farm 5100, where the wild seed detector finds nothing of the light
# lettuce seeds on dark coco (nqr-train seed-plant: detected seeds 10% top-1, labelled seeds
# 100%), adapted on its own rafts of other days (farm 5101: the same trays, crop and robots):
# 50 labelled images, the seeds of 5 seeding images among them, the base's matching networks
# kept (--rounds 0); scored on farm 5100, which adaptation never read.
# WORK=/somewhere seeds.sh (the directory run.sh ran in).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../../../.." && pwd)
source "$ROOT/.nqr-env"
cd "${WORK:?set WORK to the directory run.sh ran in}"
T="$ROOT/scripts/nqr-train"
NT="$ROOT/target/release/nqr-tools"
stamp() { echo "=== $(date -u +%H:%M:%S) $*"; }

stamp "farm 5101"
[ -d farms/outside-5101 ] || $T outside --growers 100 --seed 5101 --robots 5100 --out farms/outside-5101 > /dev/null
OUT=runs/outside-5101-50-s5
stamp "adapt 50 labels, seeds on 5, no self-training"
$T adapt --data farms/outside-5101 --base "$ROOT/models-wild/checkpoints" --models "$ROOT/models-wild" \
  --labels 50 --seed-labels 5 --rounds 0 --out "$OUT" --quiet > "$OUT.log"
stamp eval
$NT eval --data farms/outside-5100 --models "$OUT" --plant-cover soil-contrast --min-aligned 0 \
  --json runs/eval-outside-5101-50-s5-outside-5100.json > /dev/null
stamp done
