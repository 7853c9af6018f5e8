"""The classical baselines: scoring is right, and they run on a farm."""

import numpy as np

from nqr_train import baseline
from nqr_train.sim import config, farm


def test_rank_metrics_count_ties_against_the_true_match():
    scores = np.array([[0.9, 0.1, 0.2], [0.5, 0.5, 0.1], [0.1, 0.2, 0.3]])
    m = baseline.rank_metrics(scores, np.array([0, 1, 0]))
    # Query 0: rank 0. Query 1: tied with another -> rank 1. Query 2: rank 2.
    assert m["top1"] == round(100 / 3, 1)
    assert m["top3"] == 100.0


def test_ncc_finds_rafts_whose_soil_persists_and_features_run(tmp_path):
    # The easy preset keeps most of the soil pattern: a correct NCC must find the rafts.
    cfg = config.preset("easy", growers=3, seed=2, captures=1)
    farm.generate(cfg, tmp_path, workers=2, progress=False)
    res = baseline.run(tmp_path, methods=("ncc", "orb"), progress=False, max_feature_queries=2)
    assert res["methods"]["ncc"]["top1"] >= 80.0
    assert res["methods"]["orb"]["queries"] == 2
    for key in ("top1", "top3", "queries", "candidates"):
        assert key in res
    assert res["candidates"] == sum(len(b) for b in farm.plan(cfg).benches)
