"""Diagnosis only: do the queries the codes get wrong have badly fitted grids? Rank of the
true grow raft in the window, and each raft's largest vertex error (cells) against the labels:
  python failures.py runs/failures-3104.pkl farms/heldout-3104
"""
import pickle, json, sys, numpy as np
from collections import Counter
farm = sys.argv[2]
D = pickle.load(open(sys.argv[1], "rb"))
d, allowed, truth = D["d"], D["allowed"], D["truth"]
lab = {json.loads(l)["image"]: json.loads(l) for l in open(f"{farm}/labels/growing.jsonl")}
slab = {json.loads(l)["image"]: json.loads(l) for l in open(f"{farm}/labels/seeding.jsonl")}
meta = json.load(open(f"{farm}/farm.json")); rows, cols = meta.get("rows", 8), meta.get("cols", 12)
def verr(fit, lab_raft):
    v = np.array(fit["vertices"]); t = np.array(lab_raft["vertices"])
    if v.shape != t.shape: return np.inf
    cell = np.linalg.norm(t[0] - t[1])
    e1 = np.linalg.norm(v - t, axis=1).max(); e2 = np.linalg.norm(v[::-1] - t, axis=1).max()
    return min(e1, e2) / cell
# grow raft vertex error, per cut index
gerr = []
for gid, c in zip(D["cut_ids"], D["centres"]):
    img, k = gid.rsplit("#", 1)
    ok = [r for r in D["fits"][img] if not r["reason"] and r["vertices"]]
    fit = ok[int(k)]
    L = lab[img]["rafts"]
    j = int(np.argmin([np.linalg.norm(np.array(r["corners"]).mean(0) - c) for r in L]))
    gerr.append(verr(fit, L[j]))
gerr = np.array(gerr)
serr = []
for img in D["s_imgs"]:
    ok = [r for r in D["fits"][img] if not r["reason"] and r["vertices"]]
    L = slab[img]["rafts"] if "rafts" in slab[img] else [slab[img]["raft"]] if isinstance(slab[img].get("raft"), dict) else [slab[img]]
    serr.append(verr(ok[0], L[0]) if "vertices" in L[0] else np.nan)
serr = np.array(serr)
q = np.nonzero(truth >= 0)[0]
dw = np.where(allowed, d, np.inf)
rank = np.array([(dw[i] < dw[i, truth[i]]).sum() for i in q])
right = rank == 0
print("queries", len(q), "top1 in window", right.mean(), "unknown truth", (truth < 0).sum(), "of", len(truth))
print("rank of failures", Counter(np.minimum(rank[~right], 10)))
ge = gerr[truth[q]]; se = serr[q]
for name, e in (("grow", ge), ("seed", se)):
    for lo, hi in ((0, .1), (.1, .25), (.25, .5), (.5, 1), (1, np.inf)):
        m = (e >= lo) & (e < hi)
        print(f"{name} vertex err [{lo},{hi}) cells: n={m.sum()} top1={right[m].mean() if m.sum() else None}")
print("failures by grow err >0.25:", ((ge >= .25) & ~right).sum(), "of", (~right).sum())
# margin of true vs best among failures
gap = np.array([dw[i, truth[i]] - np.min(dw[i]) for i in q])
print("failure gap quantiles", np.quantile(gap[~right], [.1, .25, .5, .75, .9]).round(3), "typical d true", np.median(dw[q, truth[q]]).round(3))
