"""How far the fitted grid vertices lie from their labels, per side: the mean offset and the
spread (docs/results.md, "A farm from another renderer").
  nqr-tools align --data FARM --models models-wild > aligned.json
  python vertex_error.py FARM aligned.json"""
import json
import sys

import numpy as np

from nqr_train.dataset import Farm

farm, aligned = Farm.open(sys.argv[1]), json.loads(open(sys.argv[2]).read())
for side, labels in (("seeding", farm.seeding_labels()), ("growing", farm.growing_labels())):
    errors = []
    for lab in labels:
        found = [np.array(r["vertices"]) for r in aligned.get(lab["image"], []) if r.get("vertices")]
        truths = [lab["vertices"]] if side == "seeding" else [r["vertices"] for r in lab["rafts"]]
        for t in map(np.array, truths):
            # The fitted raft nearest this label, read either way round (a raft shows no turn).
            fits = [v - t for f in found if f.shape == t.shape for v in (f, f[::-1])]
            best = min(fits, key=lambda e: np.abs(e).mean(), default=None)
            if best is not None and np.abs(best).mean() < 20:  # px: the same raft, not a neighbour
                errors.append(best)
    if not errors:
        print(f"{side}: no fitted raft near a label")
        continue
    e = np.concatenate(errors)
    print(f"{side}: {len(errors)} rafts; mean offset px {e.mean(0).round(2).tolist()}, "
          f"RMS {np.sqrt((e**2).sum(1).mean()):.2f}, median {np.median(np.linalg.norm(e, axis=1)):.2f}")
