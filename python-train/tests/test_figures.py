"""Every tool's figures are None over an empty set, never 0 or 100%."""

import numpy as np
import pytest

from nqr_train import baseline, operating_point
from nqr_train.figures import mean, pct


def test_figures_over_nothing_are_none():
    assert pct(0, 0) is None and mean([], 2) is None
    assert pct(0, 4) == 0.0 and pct(1, 3) == 33.3 and mean([1, 2], 2, 100) == 150.0


def test_baseline_ranks_over_no_queries_and_one_candidate():
    none = baseline.rank_metrics(np.zeros((0, 5)), np.zeros(0, dtype=int))
    assert none["top1"] is None and none["mean_percentile"] is None
    one = baseline.rank_metrics(np.ones((3, 1)), np.zeros(3, dtype=int))
    assert one["top1"] == 100.0 and one["mean_percentile"] is None  # a rank means nothing alone


def test_the_operating_point_needs_true_seeds_and_reads_no_detections_as_zero():
    rows = [
        {"pile_bias": 0.0, "precision": None, "recall": 0.0},  # nothing detected
        {"pile_bias": 0.5, "precision": 90.0, "recall": 80.0},
    ]
    assert operating_point.choose(rows)["pile_bias"] == 0.5
    with pytest.raises(ValueError, match="no true seeds"):
        operating_point.choose([{"pile_bias": 0.0, "precision": None, "recall": None}])
