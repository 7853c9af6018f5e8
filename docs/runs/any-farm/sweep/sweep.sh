#!/usr/bin/env bash
# Top-1 against labels spent, with the matching networks of more-batches.sh's last set
# (self-trained on three unlabelled batches, 0 hand-matched pairs) held fixed: only the
# alignment networks change with the label count, fine-tuned from the wild base on
# farm 3104's labels; scored on heldout farm 3100. Run from rebuild.sh's directory
# after more-batches.sh: WORK=/somewhere sweep.sh.
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../../../.." && pwd)
source "$ROOT/.nqr-env"
cd "${WORK:?set WORK to the directory rebuild.sh ran in}"
T="$ROOT/scripts/nqr-train"
NT="$ROOT/target/release/nqr-tools"
stamp() { echo "=== $(date -u +%H:%M:%S) $*"; }

stamp base  # the wild base's alignment, the three-batch set's matching networks
rm -rf runs/sweep-base runs/sweep-ckpt
cp -r runs/wild-base/models runs/sweep-base
mkdir runs/sweep-ckpt && cp runs/u9c3b3-3104-3102-3106/checkpoints/matching.pt runs/sweep-ckpt/
$T export --checkpoints runs/sweep-ckpt --out runs/sweep-base --merge > /dev/null
for n in 0 10 25 100; do
  set="runs/sweep-base"
  if [ "$n" != 0 ]; then
    stamp "adapt $n"
    $T adapt --data farms/heldout-3104 --base runs/wild-base --models runs/sweep-base \
      --labels "$n" --rounds 0 --out "runs/sweep-$n" --quiet > /dev/null
    set="runs/sweep-$n"
  fi
  stamp "eval $n"
  $NT eval --data farms/heldout-3100 --models "$set" --plant-cover soil-contrast --min-aligned 0 \
    --json "runs/eval-sweep-$n-heldout-3100.json" > /dev/null
done
stamp done
