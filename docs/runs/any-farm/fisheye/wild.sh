#!/usr/bin/env bash
# After run.sh: the wild base's alignment networks fine-tuned on a wild farm (the
# training style, not a held-out one) with half its grower cameras fisheyes, its
# simulator labels (no pair matched by hand, the matching networks the base's), then
# scored on run.sh's held-out farm 3410 through both lenses: what putting fisheyes
# into the domain randomization would buy, before any label of the farm scored.
# WORK=/somewhere wild.sh (the directory run.sh ran in).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../../../.." && pwd)
source "$ROOT/.nqr-env"
cd "${WORK:?set WORK to the directory run.sh ran in}"
T="$ROOT/scripts/nqr-train"
NT="$ROOT/target/release/nqr-tools"
stamp() { echo "=== $(date -u +%H:%M:%S) $*"; }

stamp farm
[ -d farms/wild-3420-fisheye-half ] || $T sim --preset wild --growers 60 --seed 3420 --captures 1 \
  --set grow_fisheye=0.5 --workers 2 --quiet --out farms/wild-3420-fisheye-half
stamp adapt
$T adapt --data farms/wild-3420-fisheye-half --base "$ROOT/models-wild/checkpoints" --models "$ROOT/models-wild" \
  --labels 160 --rounds 0 --out runs/wild-fisheye-160 --quiet > runs/wild-fisheye-160.log 2>&1
for lens in fisheye pinhole; do
  stamp "eval $lens"
  $NT eval --data "farms/heldout-3410-$lens" --models runs/wild-fisheye-160 --plant-cover soil-contrast \
    --min-aligned 0 --json "runs/eval-fisheye-heldout-3410-$lens-wild-fisheye-160.json" > /dev/null
done
stamp done
