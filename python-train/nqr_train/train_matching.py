"""Training and evaluating the matching networks on ground-truth-aligned rafts.

Losses (paper §III-D): a raft-level triplet loss L^E on the ensembled embeddings of
both heads (F = 16 and 128) and a patch-level triplet loss L^P on the patch
features. Negatives follow the paper's hard-negative mix: every batch is built of
pairs whose grow rafts share a grower (the hardest: same bench, same light), the
rest from anywhere; at patch level the negatives are other cells of the same raft
and the same cell of other rafts.
"""

from __future__ import annotations

import functools
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from pytorch_metric_learning import distances, losses, reducers
from torch.nn import functional as nnf
from tqdm import tqdm

from . import locations
from .figures import mean, pct
from .models.matching import Ensembler, Side, cells, standardize
from .rafts import RaftSet


@dataclass
class TrainConf:
    steps: int = 1500
    batch: int = 32
    lr: float = 2e-3
    margin_raft: float = 0.3
    margin_patch: float = 0.3
    patch_weight: float = 0.5
    same_grower_share: float = 0.5
    shift_px: int = 2  # grow-side misalignment augmentation
    seed: int = 0
    threads: int = 2


def one_cycle(opt: torch.optim.Optimizer, lr: float, steps: int):
    """One-cycle learning rate (10% warm-up); constant for smoke runs too short for a cycle."""
    if steps < 20:
        return torch.optim.lr_scheduler.LambdaLR(opt, lambda _: 1.0)
    return torch.optim.lr_scheduler.OneCycleLR(opt, lr, total_steps=steps, pct_start=0.1)


@functools.lru_cache(maxsize=4)
def _triplet(margin: float) -> losses.TripletMarginLoss:
    return losses.TripletMarginLoss(
        margin=margin,
        distance=distances.LpDistance(normalize_embeddings=False),  # heads normalize themselves (F >= 4)
        reducer=reducers.AvgNonZeroReducer(),  # batch-all: mean over the triplets still violating the margin
    )


@functools.lru_cache(maxsize=16)
def _anchor_set_triplets(n: int, k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Every (anchor, positive, negative) within each of n anchor sets of k: (s, i) ~ (s, i), against (s, j != i)."""
    s = torch.arange(n).repeat_interleave(k * (k - 1))
    i = torch.arange(k).repeat_interleave(k - 1).repeat(n)
    j = torch.tensor([b for a in range(k) for b in range(k) if b != a], dtype=torch.long).repeat(n)
    return s * k + i, s * k + i, s * k + j


def triplet_loss(anchors: torch.Tensor, refs: torch.Tensor, margin: float) -> torch.Tensor:
    """Batch-all triplet loss over anchor sets [n x k x D] (pytorch-metric-learning).

    Anchor i of a set is positive to ref i of the same set and negative to the
    set's other refs: for the raft level one set (the batch); for the patch level
    one set per raft (its other cells) and one per cell (the other rafts' same cell).
    """
    n, k, d = anchors.shape
    labels = torch.arange(n * k)
    return _triplet(margin)(anchors.reshape(-1, d), labels, _anchor_set_triplets(n, k), refs.reshape(-1, d), labels)


def _grower_groups(rs: RaftSet) -> list[list[int]]:
    """Seeding-raft indices grouped by the grower their match lies on (groups of two or more)."""
    by_grower: dict[int, list[int]] = {}
    for s, g in enumerate(rs.match):
        by_grower.setdefault(int(rs.grower_of[g]), []).append(s)
    return [v for v in by_grower.values() if len(v) > 1]


def _pairs(rs: RaftSet, groups: list[list[int]], n: int, share: float, rng: np.random.Generator) -> np.ndarray:
    """n seeding-raft indices; about `share` of them in groups whose matches share a grower."""
    out: list[int] = []
    while len(out) < int(n * share) and groups:
        g = groups[rng.integers(len(groups))]
        k = min(len(g), 4)
        out.extend(rng.choice(g, k, replace=False).tolist())
    rest = rng.choice(len(rs.match), n, replace=False).tolist()
    for s in rest:
        if len(out) >= n:
            break
        if s not in out:
            out.append(s)
    return np.array(out[:n])


def train(rs: RaftSet, conf: TrainConf, model_conf: dict | None = None, log: Path | None = None,
          init: tuple[Side, Side] | None = None, progress: bool = True):  # fmt: skip
    """Train Φ_S and Φ_G on `rs`'s pairs: new networks of `model_conf`, or `init`'s, fine-tuned in place."""
    torch.manual_seed(conf.seed)
    torch.set_num_threads(conf.threads)
    rng = np.random.default_rng(conf.seed)
    if init is None:
        seed_side, grow_side = Side(model_conf), Side(model_conf)
    else:
        seed_side, grow_side = init
        seed_side.train(), grow_side.train()
    P, dims = seed_side.conf["patches"], seed_side.conf["dims"]
    params = list(seed_side.parameters()) + list(grow_side.parameters())
    opt = torch.optim.AdamW(params, lr=conf.lr, weight_decay=1e-4)
    sched = one_cycle(opt, conf.lr, conf.steps)
    n_cells = rs.rows * rs.cols
    groups = _grower_groups(rs)
    t0 = time.time()
    history = []
    bar = tqdm(range(conf.steps), desc="train matching", mininterval=5, disable=not progress)
    for step in bar:
        idx = _pairs(rs, groups, conf.batch, conf.same_grower_share, rng)
        s_img = torch.from_numpy(rs.seeding[idx])
        t = rng.integers(rs.growing.shape[1], size=len(idx))
        g_img = torch.from_numpy(rs.growing[rs.match[idx], t])
        if rng.random() < 0.5:  # turn both rafts: another plausible raft, same correspondence
            s_img, g_img = s_img.flip(1, 2), g_img.flip(1, 2)
        if conf.shift_px:
            dy, dx = rng.integers(-conf.shift_px, conf.shift_px + 1, 2)
            g_img = g_img.roll((int(dy), int(dx)), (1, 2))
        loc = torch.from_numpy(np.sort(rng.choice(n_cells, P, replace=False)))
        s_cells = cells(standardize(s_img), rs.rows, rs.cols)[:, loc]
        g_cells = cells(standardize(g_img), rs.rows, rs.cols)[:, loc]
        B = len(idx)
        fs = seed_side.patch_features(s_cells.flatten(0, 1)).view(B, P, -1)
        fg = grow_side.patch_features(g_cells.flatten(0, 1)).view(B, P, -1)
        loss_e = 0.0
        for f in dims:
            es, eg = seed_side.embed(fs, f), grow_side.embed(fg, f)
            loss_e = loss_e + triplet_loss(es[None], eg[None], conf.margin_raft)
        ps, pg = nnf.normalize(fs, dim=2), nnf.normalize(fg, dim=2)
        # Same raft, other cells: B sets of P; same cell, other rafts: P sets of B.
        loss_p = triplet_loss(ps, pg, conf.margin_patch)
        loss_p = loss_p + triplet_loss(ps.transpose(0, 1), pg.transpose(0, 1), conf.margin_patch)
        loss = loss_e + conf.patch_weight * loss_p
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        history.append((step, loss_e.item(), loss_p.item()))
        if step % 50 == 0:
            bar.set_postfix(raft=f"{loss_e.item():.3f}", patch=f"{loss_p.item():.3f}")
    seconds = time.time() - t0
    if log:
        log.write_text(json.dumps({"seconds": seconds, "history": history}) + "\n")
    return seed_side.eval(), grow_side.eval(), seconds


def train_heads(
    seed_side: Side, grow_side: Side, rs: RaftSet, patches: int, dim: int, steps: int, seed: int = 0,
    batch: int = 64, lr: float = 2e-3, margin: float = 0.3, features=None,
) -> tuple[Ensembler, Ensembler]:  # fmt: skip
    """Ensembler pair for another P or F on the frozen patch encoders (Table II's ablations)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    fs, fg = features if features is not None else raft_set_features(seed_side, grow_side, rs)
    conf = {**seed_side.conf, "patches": patches}
    hs, hg = Ensembler(conf, dim), Ensembler(conf, dim)
    opt = torch.optim.AdamW(list(hs.parameters()) + list(hg.parameters()), lr=lr, weight_decay=1e-4)
    groups = _grower_groups(rs)
    n_cells = rs.rows * rs.cols
    for _ in range(steps):
        idx = _pairs(rs, groups, min(batch, len(rs.match)), 0.5, rng)
        t = torch.from_numpy(rng.integers(fg.shape[1], size=len(idx)))
        loc = torch.from_numpy(np.sort(rng.choice(n_cells, patches, replace=False)))
        es = hs(fs[idx][:, loc])
        eg = hg(fg[torch.from_numpy(rs.match[idx]), t][:, loc])
        loss = triplet_loss(es[None], eg[None], margin)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return hs.eval(), hg.eval()


@torch.no_grad()
def raft_set_features(seed_side: Side, grow_side: Side, rs: RaftSet) -> tuple[torch.Tensor, torch.Tensor]:
    """Patch features of every seeding raft [S x cells x D] and grow raft capture [G x T x cells x D]."""
    fs = all_features(seed_side, rs.seeding, rs.rows, rs.cols)
    fg = torch.stack(
        [all_features(grow_side, rs.growing[:, t], rs.rows, rs.cols) for t in range(rs.growing.shape[1])], 1
    )
    return fs, fg


@torch.no_grad()
def all_features(side: Side, rafts: np.ndarray, rows: int, cols: int, chunk: int = 16) -> torch.Tensor:
    """[N x H x W x 3] uint8 -> patch features of every cell [N x rows*cols x D], in chunks."""
    return torch.cat([side.raft_features(torch.from_numpy(rafts[i : i + chunk]), rows, cols)
                      for i in range(0, len(rafts), chunk)])  # fmt: skip


@torch.no_grad()
def evaluate(seed_side: Side, grow_side: Side, rs: RaftSet, passes: int = 10, capture: int = 0) -> dict:
    """1-vs-1 and 1-vs-many retrieval, single and multi-pass, both heads, both grow orientations."""
    rows, cols = rs.rows, rs.cols
    P = seed_side.conf["patches"]
    fs = all_features(seed_side, rs.seeding, rows, cols)
    grow = rs.growing[:, capture]
    fg = all_features(grow_side, grow, rows, cols)
    fg_rot = all_features(grow_side, np.ascontiguousarray(grow[:, ::-1, ::-1]), rows, cols)
    res = {"queries": len(rs.seeding), "candidates": len(grow)}
    for f in seed_side.conf["dims"]:
        acc = [None, None]  # running sum of distances per grow orientation
        for c in range(passes):
            loc = torch.tensor(locations.pass_locations(c, rows * cols, P))
            es = seed_side.embed(fs[:, loc], f)
            for o, feats in enumerate((fg, fg_rot)):
                d = torch.cdist(es, grow_side.embed(feats[:, loc], f))
                acc[o] = d if acc[o] is None else acc[o] + d
            if c == 0:
                single = _ranks(torch.minimum(acc[0], acc[1]), rs.match)
        multi = _ranks(torch.minimum(acc[0], acc[1]) / passes, rs.match)
        n_c = len(grow)
        # A rank means nothing with one candidate: those figures are None, as over no queries.
        ranked = n_c > 1 and len(single) > 0
        res[f"F{f}"] = {
            # 1-vs-1: the true match beats a random other candidate (single pass).
            "one_vs_one": round(100 * float(1 - np.mean(single / (n_c - 1))), 1) if ranked else None,
            "single": _topk(single),
            "multi": _topk(multi),
            "mean_percentile": mean(multi / (n_c - 1), 2, 100) if n_c > 1 else None,
        }
    return res


def _ranks(d: torch.Tensor, match: np.ndarray) -> np.ndarray:
    true = d[torch.arange(len(match)), torch.from_numpy(match)]
    return ((d <= true[:, None]).sum(1) - 1).numpy()


def _topk(rank: np.ndarray) -> dict:
    return {f"top{k}": pct(int((rank < k).sum()), len(rank)) for k in (1, 3, 5)}


def concat(sets: list[RaftSet]) -> RaftSet:
    """Several farms as one training set (grow-raft and grower indices offset per farm)."""
    off, growers = 0, 0
    match, grower_of = [], []
    for s in sets:
        match.append(s.match + off)
        grower_of.append(s.grower_of + growers)
        off += len(s.growing)
        growers += int(s.grower_of.max()) + 1
    return RaftSet(
        np.concatenate([s.seeding for s in sets]), sum((s.seeding_ids for s in sets), []),
        np.concatenate([s.growing for s in sets]), sum((s.growing_ids for s in sets), []),
        np.concatenate(grower_of), np.concatenate(match), sets[0].rows, sets[0].cols,
    )  # fmt: skip


def main(
    train_dirs: list[Path], test_dir: Path, steps: int, out: Path, captures: int = 2, model_conf: dict | None = None
) -> dict:
    """Train on `train_dirs`, evaluate on `test_dir` (first capture), write checkpoint and JSON to `out`."""
    from . import rafts

    out.mkdir(parents=True, exist_ok=True)
    rs = concat([rafts.load(d, captures=captures) for d in train_dirs])
    test = rafts.load(test_dir, captures=1)
    conf = TrainConf(steps=steps)
    seed_side, grow_side, seconds = train(rs, conf, model_conf, log=out / "history.json")
    res = evaluate(seed_side, grow_side, test)
    res.update(
        train=[str(d) for d in train_dirs], test=str(test_dir), train_pairs=int(len(rs.match)),
        steps=steps, train_seconds=round(seconds, 1), alignment="ground truth grid", model=seed_side.conf,
    )  # fmt: skip
    torch.save(
        {"seed": seed_side.state_dict(), "grow": grow_side.state_dict(), "conf": seed_side.conf}, out / "matching.pt"
    )
    (out / "eval.json").write_text(json.dumps(res, indent=2) + "\n")
    return res
