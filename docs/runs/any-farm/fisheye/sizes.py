"""Which labelled grow rafts the box network missed, by their side at its input:
  nqr-tools align --data FARM --models MODELS > aligned.json
  python sizes.py FARM aligned.json [BOX_SCALE]
A labelled raft counts as found when a found raft's centre lies within 15 px of its own
(fitted or not). The side is the mean of the labelled corners' sides in the undistorted
image (nqr_train.align.Lens), divided by the box scale (4 for every committed set)."""

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[4] / "python-train"))
from nqr_train.align import Lens  # noqa: E402

farm, aligned = Path(sys.argv[1]), json.loads(Path(sys.argv[2]).read_text())
scale = float(sys.argv[3]) if len(sys.argv) > 3 else 4.0
sides, missed = [], []
for line in (farm / "labels" / "growing.jsonl").read_text().splitlines():
    lab = json.loads(line)
    if lab["capture"] != 0:
        continue  # nqr-tools align reads each grower's first capture
    lens = Lens.from_calibration(json.loads((farm / "cameras" / f"{lab['robot']}.json").read_text()))
    found = [np.mean(f["corners"], axis=0) for f in aligned.get(lab["image"], [])]
    for r in lab["rafts"]:
        q = lens.undistort_points(np.array(r["corners"], float))
        sides.append(np.mean([np.linalg.norm(q[i] - q[(i + 1) % 4]) for i in range(4)]) / scale)
        c = np.mean(r["vertices"], axis=0)
        missed.append(min((np.hypot(*(f - c)) for f in found), default=np.inf) > 15)
sides, missed = np.array(sides), np.array(missed)
print(f"{farm}: {len(sides)} rafts, {missed.sum()} missed; side at the box input, percentiles 5/25/50/75/95:",
      np.percentile(sides, [5, 25, 50, 75, 95]).round(1).tolist())  # fmt: skip
for lo, hi in [(0, 20), (20, 25), (25, 30), (30, 35), (35, 40), (40, 50), (50, 1000)]:
    k = (sides >= lo) & (sides < hi)
    print(f"  {lo}-{hi} px: {k.sum()} rafts, {missed[k].sum()} missed")
