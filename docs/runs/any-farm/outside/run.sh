#!/usr/bin/env bash
# Zero-shot on farms of the outside renderer (nqr-train outside), which no model set saw:
# farm 5000 (scored) and farm 5100 (another tray, crop and cameras), 100 full benches each.
# WORK=/somewhere run.sh; then adapt.sh; then python table.py (beside this file).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../../../.." && pwd)
source "$ROOT/.nqr-env"
mkdir -p "${WORK:?set WORK to a scratch directory}"/farms "$WORK"/runs
cd "$WORK"
T="$ROOT/scripts/nqr-train"
NT="$ROOT/target/release/nqr-tools"
stamp() { echo "=== $(date -u +%H:%M:%S) $*"; }

for s in 5000 5100; do
  stamp "farm $s"
  [ -d farms/outside-$s ] || $T outside --growers 100 --seed $s --out farms/outside-$s > /dev/null
done
stamp "farm 5001: farm 5000's trays, crop and robots with other rafts (adapt.sh's)"
[ -d farms/outside-5001 ] || $T outside --growers 100 --seed 5001 --robots 5000 --out farms/outside-5001 > /dev/null
for m in models-wild models; do
  for s in 5000 5100; do
    stamp "eval $m outside-$s"
    [ -f runs/eval-$m-outside-$s.json ] || $NT eval --data farms/outside-$s --models "$ROOT/$m" \
      --plant-cover soil-contrast --min-aligned 0 --json runs/eval-$m-outside-$s.json > /dev/null
  done
done
stamp done
