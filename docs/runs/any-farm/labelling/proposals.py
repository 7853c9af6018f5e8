"""How many labelled rafts a model set's proposals (nqr-train label --models) already get
right: within `tol` px of the label at every vertex, either reading of the raft."""

import json
import sys
from pathlib import Path

import numpy as np

from nqr_train import label
from nqr_train.dataset import Farm
from nqr_train.evaluate import Models

models = Models(Path(sys.argv[1]))
out = {"models": sys.argv[1]}
for root in sys.argv[2:]:
    farm = Farm.open(root)
    lab = label.Labeller(farm, label.border_of(models, None), models)
    rows, cols = farm.rows, farm.cols
    best: list[float] = []  # per labelled raft: its nearest proposal's worst vertex error (inf: none)
    proposed = 0
    items = [(x["image"], [x]) for x in farm.seeding_labels()] + [
        (x["image"], x["rafts"]) for x in farm.growing_labels() if x["capture"] == 0
    ]
    for image, rafts in items:
        got = [np.asarray(lab.grid(image, p["grid"])["vertices"]) for p in lab.propose(image)["rafts"]]
        proposed += len(got)
        for r in rafts:
            w = np.asarray(r["vertices"])
            errs = [min(np.linalg.norm(g - w, axis=1).max(), np.linalg.norm(g[::-1] - w, axis=1).max()) for g in got]
            best.append(min(errs, default=float("inf")))
    b = np.array(best)
    out[Path(root).name] = {
        "rafts": len(b),
        "proposals": proposed,
        "within_px": {str(t): int((b <= t).sum()) for t in (1, 2, 3, 5, 10)},
        "no_proposal_within_10px": int((b > 10).sum()),
        "median_px": float(np.median(b)) if len(b) else None,
    }
print(json.dumps(out, indent=1))
