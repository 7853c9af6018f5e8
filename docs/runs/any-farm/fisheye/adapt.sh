#!/usr/bin/env bash
# After run.sh: the wild base's alignment networks fine-tuned on 50 labelled images of
# another fisheye farm of the held-out look (20 growers, seed 3411: 25 seeding and 25
# bench images), no pair matched by hand and the matching networks the base's
# (--rounds 0), scored on run.sh's fisheye farm 3410, which it never saw.
# WORK=/somewhere adapt.sh (the directory run.sh ran in).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../../../.." && pwd)
source "$ROOT/.nqr-env"
cd "${WORK:?set WORK to the directory run.sh ran in}"
T="$ROOT/scripts/nqr-train"
NT="$ROOT/target/release/nqr-tools"
stamp() { echo "=== $(date -u +%H:%M:%S) $*"; }

stamp farm
[ -d farms/heldout-3411-fisheye ] || $T sim --preset heldout --growers 20 --seed 3411 --captures 1 \
  --set full_bench_share=1.0 --set grow_fisheye=1.0 --workers 2 --quiet --out farms/heldout-3411-fisheye
stamp adapt
$T adapt --data farms/heldout-3411-fisheye --base "$ROOT/models-wild/checkpoints" --models "$ROOT/models-wild" \
  --labels 50 --rounds 0 --out runs/fisheye-50 --quiet > runs/fisheye-50.log
stamp eval
$NT eval --data farms/heldout-3410-fisheye --models runs/fisheye-50 --plant-cover soil-contrast \
  --min-aligned 0 --json runs/eval-fisheye-heldout-3410-fisheye-adapted-50.json > /dev/null
stamp done
