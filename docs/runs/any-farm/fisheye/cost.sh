#!/usr/bin/env bash
# What a fisheye's larger undistorted image costs a grower: `nqr-grower encode --repeat`
# on the same grower's capture of paper farm 3401 (run.sh), pinhole and then fisheye, in
# one run, each twice in turn; prints the per-stage medians (ms) of each as JSON lines.
# WORK=/somewhere cost.sh (where run.sh put farms/).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../../../.." && pwd)
source "$ROOT/.nqr-env"
cd "${WORK:?set WORK to the directory run.sh ran in}"
G=${G:-G000}
mkdir -p cost
for lens in pinhole fisheye; do
  farm="$PWD/farms/paper-3401-$lens"
  cat > "cost/$lens.toml" <<TOML
bench = "$G"
camera_dir = "$PWD/cost"
calibration = "$farm/cameras/$G.json"
models = "$ROOT/models"
[network]
connect = ["tcp/127.0.0.1:7447"]
TOML
done
for round in 1 2; do
  for lens in pinhole fisheye; do
    img=$(ls "farms/paper-3401-$lens/growing/$G/"0000.* | head -1)
    "$ROOT/target/release/nqr-grower" encode --config "cost/$lens.toml" --threads 2 --passes 1 --repeat 10 "$img" |
      python3 -c "import json,sys; r=json.load(sys.stdin)['images'][0]; print(json.dumps({'lens': '$lens', 'round': $round, 'rafts': len(r['rafts']), 'median_ms': r['median_ms']}))"
  done
done
