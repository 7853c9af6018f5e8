"""Diagnosis only, no product figure: how far the matching goes on this look with TRUE pairs.

Fine-tunes a set's matching networks on the true pairs of farms A... (3 rounds of 500 steps
at 5e-4, the adapt rounds' recipe) and scores top-1 in the germination window on farm B.
Run from the directory holding farms/ and runs/:
  python true_pairs.py runs/u9c3b3-3104-3102-3106 farms/heldout-3104 farms/heldout-3102 farms/heldout-3106
"""
import sys, time, json, pickle
from pathlib import Path
import numpy as np, torch
from nqr_train import adapt, train_matching as tm
from nqr_train.dataset import Farm
from nqr_train.rafts import RaftSet
from nqr_train.train_matching import Side

models = Path(sys.argv[1]); score_farm = Path(sys.argv[2]); train_farms = [Path(p) for p in sys.argv[3:]]
cache = Path("runs/ceiling-cuts"); cache.mkdir(parents=True, exist_ok=True)  # the rafts as the pipeline cut them
def cut_of(p):
    f = cache / (p.name + ".pkl")
    if f.exists():
        return pickle.load(open(f, "rb"))
    farm = Farm.open(p); c = adapt.cut_farm(farm, models, progress=False); t = adapt.truth_of(farm, c)
    pickle.dump((c, t), open(f, "wb")); return c, t
conf = adapt.AdaptConf()
def load():
    ck = torch.load(models / "checkpoints/matching.pt", map_location="cpu", weights_only=False)
    s, g = Side(ck["conf"]), Side(ck["conf"]); s.load_state_dict(ck["seed"]); g.load_state_dict(ck["grow"])
    return s.eval(), g.eval()
sc, st = cut_of(score_farm)
allowed = adapt.allowed_pairs(sc, conf.germination_days)
def score(s, g, passes=10):
    d, _ = adapt.distances(s, g, sc, 8, 12, passes)
    return adapt._score(d, allowed, st)
s, g = load()
print("base", score(s, g), "passes20", score(s, g, 20), flush=True)
cuts = [cut_of(p) for p in train_farms]
cut = adapt.join_cuts([c for c, _ in cuts]); truth = adapt.join_truths([c for c, _ in cuts], [t for _, t in cuts])
q = np.nonzero(truth >= 0)[0]
# true readings: rotated_180 from the correspondence isn't in the cut; take the better reading by the current codes
d, reading = adapt.distances(s, g, cut, 8, 12, conf.passes)
turned = reading[q, truth[q]] == 1
seeds = np.where(turned[:, None, None, None], cut.seeding[q, ::-1, ::-1], cut.seeding[q])
rs = RaftSet(np.ascontiguousarray(seeds), [cut.seeding_images[i] for i in q], cut.growing[:, None],
             cut.growing_ids, cut.grower_of, truth[q], 8, 12)
for r in range(3):
    t0 = time.time()
    s, g, _ = tm.train(rs, tm.TrainConf(steps=500, batch=32, lr=5e-4, seed=r), init=(s, g), progress=False)
    print("oracle round", r, len(q), "pairs", score(s, g), round(time.time() - t0), "s", flush=True)
