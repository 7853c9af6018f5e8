#!/usr/bin/env bash
# Fisheye grower cameras: the same farm drawn twice, once with the growers' pinhole
# cameras and once with every grower's camera a fisheye (100-124 degrees across, closer
# to the bench; the seeding side and the rafts are the same), scored zero-shot. The
# paper look with the committed models, the held-out look with models-wild; nothing
# here trains or chooses a setting. WORK=/somewhere run.sh (farms/ and runs/ there).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../../../.." && pwd)
source "$ROOT/.nqr-env"
cd "${WORK:?set WORK to a directory for farms/ and runs/}"
mkdir -p farms runs
T="$ROOT/scripts/nqr-train"
NT="$ROOT/target/release/nqr-tools"
stamp() { echo "=== $(date -u +%H:%M:%S) $*"; }

for lens in pinhole fisheye; do
  fish=0.0; [ "$lens" = fisheye ] && fish=1.0
  stamp "farms, $lens"
  [ -d "farms/paper-3401-$lens" ] || $T sim --preset paper --growers 100 --seed 3401 --captures 1 \
    --set grow_fisheye=$fish --workers 2 --quiet --out "farms/paper-3401-$lens"
  [ -d "farms/heldout-3410-$lens" ] || $T sim --preset heldout --growers 100 --seed 3410 --captures 1 \
    --set full_bench_share=1.0 --set grow_fisheye=$fish --workers 2 --quiet --out "farms/heldout-3410-$lens"
done
for lens in pinhole fisheye; do
  stamp "eval paper, $lens"
  $NT eval --data "farms/paper-3401-$lens" --models "$ROOT/models" --min-aligned 0 \
    --json "runs/eval-fisheye-paper-3401-$lens.json" > /dev/null
  stamp "eval heldout, $lens"
  $NT eval --data "farms/heldout-3410-$lens" --models "$ROOT/models-wild" --plant-cover soil-contrast \
    --min-aligned 0 --json "runs/eval-fisheye-heldout-3410-$lens.json" > /dev/null
done
stamp done
