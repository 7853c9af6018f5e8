#!/usr/bin/env bash
# After rebuild.sh: the matching networks self-trained again from the wild base on
# two batches of farm 3100's robots, 3104 (whose LABELS labels, 50 unless set, fitted
# the alignment networks) and 3102, unlabelled, over 9 rounds up to 90% of the
# seeding rafts; scored on heldout farm 3100; then three more rounds, then a third
# batch. Run from rebuild.sh's directory, with the LABELS it ran with:
# WORK=/somewhere [LABELS=N] more-batches.sh. 2 h 6 min on 2 cores (sim 7, adapt 66,
# eval 6, adapt 17, eval 5, sim 3, adapt 16, eval 6), jobs beside it at first.
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../../../.." && pwd)
source "$ROOT/.nqr-env"
cd "${WORK:?set WORK to the directory rebuild.sh ran in}"
T="$ROOT/scripts/nqr-train"
NT="$ROOT/target/release/nqr-tools"
stamp() { echo "=== $(date -u +%H:%M:%S) $*"; }
LABELS=${LABELS:-50}
A=adapt$LABELS-3104
S=$([ "$LABELS" = 50 ] || echo "-l$LABELS")  # the 50-label chain keeps its names
drawn() { [ -e "farms/$1/summary.json" ]; }

stamp farm  # another batch of farm 3100's robots: the same cameras, other rafts
drawn heldout-3102 || $T sim --preset heldout --growers 100 --seed 3102 --captures 1 --set full_bench_share=1.0 \
  --set robots_seed=3100 --out farms/heldout-3102
stamp adapt  # --labels 0: the alignment networks stay those rebuild.sh's adapt fitted
$T adapt --data farms/heldout-3104 --unlabelled farms/heldout-3102 --base runs/wild-base \
  --models runs/$A --labels 0 --rounds 9 --max-share 0.9 --pairs-from seed-plant \
  --out runs/u9-3104-3102$S --quiet > runs/u9-3104-3102$S.out
stamp eval
$NT eval --data farms/heldout-3100 --models runs/u9-3104-3102$S --plant-cover soil-contrast --min-aligned 0 \
  --json runs/eval-u9-3104-3102$S-heldout-3100.json > /dev/null
# Then three more rounds from that set, pairs picked by the codes alone (1,012 s with
# the machine to itself; eval 5 min).
stamp adapt-more
$T adapt --data farms/heldout-3104 --unlabelled farms/heldout-3102 --base runs/u9-3104-3102$S/checkpoints \
  --models runs/u9-3104-3102$S --labels 0 --rounds 3 --max-share 0.9 --pairs-from codes \
  --out runs/u9c3-3104-3102$S --quiet > runs/u9c3-3104-3102$S.out
stamp eval
$NT eval --data farms/heldout-3100 --models runs/u9c3-3104-3102$S --plant-cover soil-contrast --min-aligned 0 \
  --json runs/eval-u9c3-3104-3102$S-heldout-3100.json > /dev/null
# A third batch, and two more rounds from the last set (sim 200 s, adapt 949 s, eval 5 min).
stamp farm-3106
drawn heldout-3106 || $T sim --preset heldout --growers 100 --seed 3106 --captures 1 --set full_bench_share=1.0 \
  --set robots_seed=3100 --out farms/heldout-3106
stamp adapt-three
$T adapt --data farms/heldout-3104 --unlabelled farms/heldout-3102 farms/heldout-3106 \
  --base runs/u9c3-3104-3102$S/checkpoints --models runs/u9c3-3104-3102$S --labels 0 --rounds 2 --max-share 0.9 \
  --pairs-from codes --out runs/u9c3b3-3104-3102-3106$S --quiet > runs/u9c3b3$S.out
stamp eval
$NT eval --data farms/heldout-3100 --models runs/u9c3b3-3104-3102-3106$S --plant-cover soil-contrast --min-aligned 0 \
  --json runs/eval-u9c3b3$S-heldout-3100.json > /dev/null
stamp done
