"""The matching networks: shapes, the cell layout, and a training smoke run."""

import numpy as np
import torch

from nqr_train import rafts
from nqr_train.models.matching import Side, cells, standardize
from nqr_train.train_matching import TrainConf, evaluate, train


def test_cells_are_cut_row_major():
    x = torch.zeros(1, 1, 2 * 4, 3 * 4)
    for r in range(2):
        for c in range(3):
            x[0, 0, r * 4 : (r + 1) * 4, c * 4 : (c + 1) * 4] = r * 3 + c
    out = cells(x, 2, 3)
    assert out.shape == (1, 6, 1, 4, 4)
    assert [int(out[0, i].mean()) for i in range(6)] == list(range(6))


def test_standardize_removes_a_colour_cast():
    rng = np.random.default_rng(0)
    raft = rng.integers(0, 120, (1, 64, 96, 3)).astype(np.uint8)
    tinted = np.clip(raft * np.array([1.3, 0.8, 1.2]), 0, 255).astype(np.uint8)
    a, b = standardize(torch.from_numpy(raft)), standardize(torch.from_numpy(tinted))
    assert torch.corrcoef(torch.stack([a.flatten(), b.flatten()]))[0, 1] > 0.99


def test_embeddings_are_unit_length_for_each_head():
    side = Side()
    feats = side.patch_features(torch.randn(2 * 22, 3, 32, 32)).view(2, 22, -1)
    for f in (16, 128):
        e = side.embed(feats, f)
        assert e.shape == (2, f)
        assert torch.allclose(e.norm(dim=1), torch.ones(2), atol=1e-5)


def test_training_runs_and_evaluation_reports_every_table(small_farm):
    rs = rafts.load(small_farm, captures=2, progress=False)
    assert rs.seeding.shape[1:] == (rs.rows * 32, rs.cols * 32, 3)
    s, g, _ = train(rs, TrainConf(steps=2, batch=8, threads=1))
    res = evaluate(s, g, rafts.load(small_farm, captures=1, progress=False), passes=2)
    assert res["queries"] == len(rs.seeding)
    for f in ("F16", "F128"):
        assert set(res[f]["multi"]) == {"top1", "top3", "top5"}
        assert 0 <= res[f]["one_vs_one"] <= 100


def test_triplet_loss_is_batch_all_over_each_anchor_set():
    from nqr_train.train_matching import triplet_loss

    torch.manual_seed(0)
    a, r = torch.randn(3, 4, 8), torch.randn(3, 4, 8)
    terms = []
    for s in range(3):
        for i in range(4):
            for j in range(4):
                if i != j:
                    t = (a[s, i] - r[s, i]).norm() - (a[s, i] - r[s, j]).norm() + 0.3
                    terms.append(max(float(t), 0.0))
    active = [t for t in terms if t > 0]
    assert abs(triplet_loss(a, r, 0.3).item() - sum(active) / len(active)) < 1e-5
