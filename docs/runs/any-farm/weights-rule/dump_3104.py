"""Distances on adaptation farm 3104 for choosing the fused weighting rule (truth read only to score).

Run from the repository root with the training venv: python docs/runs/any-farm/weights-rule/dump_3104.py
(after the six-round adaptation of docs/results.md), then rules.py; rules.out is its output.
"""
import sys, numpy as np, torch
from pathlib import Path
from nqr_train import adapt, seedplant
from nqr_train.dataset import Farm
from nqr_train.models.matching import Side
farm = Farm.open(Path("farms/heldout-3104"))
models = Path("runs/any-sp50big6/adapted-50")
cut = adapt.cut_farm(farm, models, False, seed_plant=True)
truth = adapt.truth_of(farm, cut)
teacher, turned = seedplant.readings(cut.seed_patterns, cut.plant_patterns)
out = {"teacher": teacher, "truth": truth, "st": cut.seeding_time, "gt": cut.growing_time}
for name, p in (("base", "runs/wild-inv-base/matching.pt"), ("r6", str(models / "checkpoints/matching.pt"))):
    ck = torch.load(p, map_location="cpu", weights_only=False)
    a, b = Side(ck["conf"]), Side(ck["conf"]); a.load_state_dict(ck["seed"]); b.load_state_dict(ck["grow"]); a.eval(); b.eval()
    out[name], _ = adapt.distances(a, b, cut, farm.rows, farm.cols, 10)
np.savez("runs/weights-rule-3104.npz", **out)
print("saved", {k: v.shape for k, v in out.items()})
