"""Four outer grid corners -> every vertex and the outline, against the simulator's labels."""

import json
import sys
from pathlib import Path

import numpy as np

from nqr_train import align, label
from nqr_train.dataset import Farm

out = {}
for root in sys.argv[1:]:
    farm = Farm.open(root)
    lenses = align.lenses(farm)
    rows, cols = farm.rows, farm.cols
    rafts = [(lab["robot"], lab) for lab in farm.seeding_labels()] + [
        (lab["robot"], r) for lab in farm.growing_labels() for r in lab["rafts"]
    ]
    errs, raw = [], []
    for robot, r in rafts:
        v, c = label.grid_from_corners(lenses[robot], label.outer_corners(r["vertices"], rows, cols), rows, cols, 0.375)
        w = np.asarray(r["vertices"])
        e = min(np.linalg.norm(v - w, axis=1).max(), np.linalg.norm(v[::-1] - w, axis=1).max())
        errs.append(e)
        H = align.fit_grid(
            np.array([[0, 0], [cols, 0], [cols, rows], [0, rows]], float), label.outer_corners(w, rows, cols)
        )
        q = align.apply_h(H, align.grid_points(rows, cols))
        raw.append(np.linalg.norm(q - w, axis=1).max())
    out[Path(root).name] = {
        "rafts": len(rafts),
        "max_px": float(np.max(errs)),
        "median_px": float(np.median(errs)),
        "raw_homography_max_px": float(np.max(raw)),
        "raw_homography_median_px": float(np.median(raw)),
    }
print(json.dumps(out, indent=1))
