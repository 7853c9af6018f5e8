"""Diagnosis only: one long round on a set's own pseudo-pairs (mutual best by the codes, the
`share` with the largest margins) at a higher rate; top-1 in the window on farm B. Run after
true_pairs.py (whose cut rafts it reads), from the directory holding farms/ and runs/:
  python long_round.py runs/u9c3b3-3104-3102-3106 farms/heldout-3104 1500 0.002 0.9 set \
    farms/heldout-3104 farms/heldout-3102 farms/heldout-3106
"""
import sys, time, pickle
from pathlib import Path
import numpy as np, torch
from nqr_train import adapt, train_matching as tm
from nqr_train.rafts import RaftSet
from nqr_train.train_matching import Side
models, score_farm = Path(sys.argv[1]), Path(sys.argv[2])
steps, lr, share, init = int(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5]), sys.argv[6]
train_farms = [Path(p) for p in sys.argv[7:]]
cache = Path("runs/ceiling-cuts")  # true_pairs.py cuts them
cut_of = lambda p: pickle.load(open(cache / (p.name + ".pkl"), "rb"))
def load(p):
    ck = torch.load(p, map_location="cpu", weights_only=False)
    s, g = Side(ck["conf"]), Side(ck["conf"]); s.load_state_dict(ck["seed"]); g.load_state_dict(ck["grow"])
    return s.eval(), g.eval()
sc, st = cut_of(score_farm); allowed_sc = adapt.allowed_pairs(sc, (7.0, 14.0))
score = lambda s, g: adapt._score(adapt.distances(s, g, sc, 8, 12, 10)[0], allowed_sc, st)
s, g = load(models / "checkpoints/matching.pt")
cuts = [cut_of(p) for p in train_farms]
cut = adapt.join_cuts([c for c, _ in cuts]); truth = adapt.join_truths([c for c, _ in cuts], [t for _, t in cuts])
d, reading = adapt.distances(s, g, cut, 8, 12, 10)
allowed = adapt.allowed_pairs(cut, (7.0, 14.0))
ps, pg, _ = adapt.select_pairs(d, allowed, share)
print("pairs", len(ps), "precision", float(np.mean(truth[ps] == pg)), flush=True)
turned = reading[ps, pg] == 1
seeds = np.where(turned[:, None, None, None], cut.seeding[ps, ::-1, ::-1], cut.seeding[ps])
rs = RaftSet(np.ascontiguousarray(seeds), [cut.seeding_images[i] for i in ps], cut.growing[:, None],
             cut.growing_ids, cut.grower_of, pg, 8, 12)
if init == "base":
    s, g = load(Path("runs/wild-base/matching.pt"))
t0 = time.time()
s, g, _ = tm.train(rs, tm.TrainConf(steps=steps, batch=32, lr=lr, seed=7), init=(s, g), progress=False)
print("long round", steps, lr, init, score(s, g), round(time.time() - t0), "s", flush=True)
torch.save({"seed": s.state_dict(), "grow": g.state_dict(), "conf": s.conf}, f"runs/ceiling-long-{init}-{steps}-{lr}.pt")
