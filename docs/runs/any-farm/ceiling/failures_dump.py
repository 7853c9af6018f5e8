"""Diagnosis only: the code distances of a set on a farm, and the pipeline's fits, for
failures.py. From the directory holding farms/ and runs/:
  python failures_dump.py farms/heldout-3104 runs/u9c3b3-3104-3102-3106 runs/failures-3104.pkl
"""
import json, sys, pickle
from pathlib import Path
import numpy as np, torch
from nqr_train import adapt
from nqr_train.dataset import Farm
from nqr_train.train_matching import Side

farm_dir, models = Path(sys.argv[1]), Path(sys.argv[2])
farm = Farm.open(farm_dir)
cut = adapt.cut_farm(farm, models, progress=False)
truth = adapt.truth_of(farm, cut)
ck = torch.load(models / "checkpoints/matching.pt", map_location="cpu", weights_only=False)
s, g = Side(ck["conf"]), Side(ck["conf"])
s.load_state_dict(ck["seed"]); g.load_state_dict(ck["grow"]); s.eval(); g.eval()
d, reading = adapt.distances(s, g, cut, farm.rows, farm.cols, adapt.AdaptConf().passes)
allowed = adapt.allowed_pairs(cut, adapt.AdaptConf().germination_days)
fits = adapt.pipeline_fits(farm, models)
pickle.dump(dict(d=d, reading=reading, allowed=allowed, truth=truth, cut_ids=cut.growing_ids,
                 s_imgs=cut.seeding_images, centres=cut.centres, fits=fits), open(sys.argv[3], "wb"))
