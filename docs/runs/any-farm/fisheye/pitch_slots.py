"""How many labelled grow rafts one farm-wide slot grid puts in another slot: the rule the
loopback farm (nqr_train.farmrun) used before it gave each grower its camera's slot centres
(the classic pitch of 9 x 13 cells at the farm's grow_ppc, centred on the image; the
grower's `[bench_layout]` rule, nearest grid point):
  python pitch_slots.py FARM [FARM...]   (simulated farms: truth/params.json)"""

import json
import sys
from pathlib import Path

import numpy as np

for farm in map(Path, sys.argv[1:]):
    cfg = json.loads((farm / "truth" / "params.json").read_text())["config"]
    rows, cols = cfg["bench_rows"], cfg["bench_cols"]
    pitch = np.array([9.0, 13.0]) * float(cfg["grow_ppc"])
    wrong = n = 0
    for line in (farm / "labels" / "growing.jsonl").read_text().splitlines():
        lab = json.loads(line)
        cam = json.loads((farm / "cameras" / f"{lab['robot']}.json").read_text())
        centre = np.array([cam["width"], cam["height"]]) / 2
        for r in lab["rafts"]:
            x, y = (np.mean(r["vertices"], axis=0) - centre) / pitch + [(cols - 1) / 2, (rows - 1) / 2]
            slot = int(np.clip(np.round(y), 0, rows - 1)) * cols + int(np.clip(np.round(x), 0, cols - 1))
            n, wrong = n + 1, wrong + (slot != r["slot"])
    print(f"{farm}: {wrong} of {n} labelled grow rafts in another slot")
