"""Weighting rules for the fused seeder on adaptation farm 3104 (truth read only to score):
python docs/runs/any-farm/weights-rule/rules.py after dump_3104.py; its output is rules.out.
"""
import numpy as np
z = np.load("runs/weights-rule-3104.npz")
T, truth = z["teacher"], z["truth"]
age = z["gt"][None, :] - z["st"][:, None]
allowed = (age >= 7) & (age <= 14)

def rowstd(d):
    out = np.full(d.shape, np.inf)
    for i in range(len(d)):
        m = allowed[i] & np.isfinite(d[i])
        v = d[i][m]
        if len(v) < 2: continue
        med = np.median(v); mad = np.median(np.abs(v - med)) or v.std() or 1.0
        out[i, m] = (d[i][m] - med) / mad
    return out

def top1(f):
    q = truth >= 0
    f = np.where(allowed, f, np.inf)
    return round(100 * float(np.mean(f[q].argmin(1) == truth[q])), 1)

def decided(f, margin=3.0, most=500):
    f = np.where(allowed, f, np.inf)
    o = np.argsort(f, 1); b = o[:, 0]
    d1 = f[np.arange(len(f)), b]; d2 = f[np.arange(len(f)), o[:, 1]]
    m = d2 - d1
    s = np.nonzero(np.isfinite(d1) & (m >= margin))[0]
    return s, b[s]

for name in ("base", "r6"):
    C = rowstd(z[name]); S = rowstd(T)
    def fuse(w): return np.where(np.isfinite(S), w[0] * C + w[1] * S, w[0] * C)
    eq = fuse((1, 1))
    s, g = decided(eq)
    zc, zs = C[s, g], S[s, g]
    ok = np.isfinite(zs)
    zc, zs = zc[ok], zs[ok]
    prec = np.mean(truth[s] == g)
    rules = {}
    rules["equal"] = (1.0, 1.0)
    c, sd = max(0.1, -np.median(zc)), max(0.1, -np.median(zs)); rules["median shift"] = (c, sd)
    # Fisher (diagonal): shift over the true pairs' variance plus the impostors'.
    vi = [np.var(x[allowed & np.isfinite(x)]) for x in (C, S)]
    rules["fisher"] = (max(0.01, -zc.mean()) / (zc.var() + vi[0]), max(0.01, -zs.mean()) / (zs.var() + vi[1]))
    rules["fisher robust"] = (max(0.01, -np.median(zc)) / ((1.4826*np.median(np.abs(zc-np.median(zc))))**2 + 1.4826**2),
                              max(0.01, -np.median(zs)) / ((1.4826*np.median(np.abs(zs-np.median(zs))))**2 + 1.4826**2))
    # agreement: how often each side alone puts the decided raft first
    ac = np.mean(np.where(allowed, C, np.inf)[s].argmin(1) == g); as_ = np.mean(np.where(allowed, S, np.inf)[s].argmin(1) == g)
    lg = lambda a: max(0.05, np.log(max(a, 1e-3) / max(1 - a, 1e-3)))
    rules["agreement logit"] = (lg(ac), lg(as_))
    n = len(s); K = np.mean(allowed.sum(1))
    sm = lambda a: (a * n + 1) / (n + 2)
    rules["logit laplace"] = (lg(sm(ac)), lg(sm(as_)))
    npw = lambda a: max(0.05, np.log(sm(a) * (K - 1) / (1 - sm(a))))
    rules["nitzan-paroush"] = (npw(ac), npw(as_))
    print(f"{name}: codes {top1(C)} seeds {top1(S)}; decided {len(s)} ({100*prec:.1f}% right), agreement codes {ac:.3f} seeds {as_:.3f}")
    for k, w in rules.items():
        w = (2 * w[0] / (w[0] + w[1]), 2 * w[1] / (w[0] + w[1]))
        print(f"  {k:16s} w=({w[0]:.2f}, {w[1]:.2f}) top1 {top1(fuse(w))}")
    best = max(((top1(fuse((a, 2 - a))), a) for a in np.linspace(0, 2, 21)))
    print("  oracle sweep", best)

print("loop (decide with the weights, learn from the decisions):")
for name in ("base", "r6"):
    C = rowstd(z[name]); S = rowstd(T)
    def fuse(w): return np.where(np.isfinite(S), w[0] * C + w[1] * S, w[0] * C)
    w = (1.0, 1.0)
    for it in range(6):
        f = fuse(w); s, g = decided(f)
        ok = np.isfinite(S[s, g]); s, g = s[ok], g[ok]
        ac = np.mean(np.where(allowed, C, np.inf)[s].argmin(1) == g); as_ = np.mean(np.where(allowed, S, np.inf)[s].argmin(1) == g)
        n = len(s); sm = lambda a: (a * n + 1) / (n + 2)
        lg = lambda a: max(0.1, np.log(a / (1 - a)))
        a, b = lg(sm(ac)), lg(sm(as_)); w = (2 * a / (a + b), 2 * b / (a + b))
        print(f"  {name} it {it}: decided {n} ({100*np.mean(truth[s]==g):.1f}% right) agree {ac:.3f}/{as_:.3f} -> w ({w[0]:.2f}, {w[1]:.2f}) top1 {top1(fuse(w))}")
