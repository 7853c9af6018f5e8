"""Seed-plant matching (nqr_train.seedplant): a raft's seeds find its plants, turned or
not; nothing matches nothing; the batch distances are the pairwise ones."""

import numpy as np

from nqr_train import seedplant


def _shares(seeds_uv: np.ndarray, rows: int, cols: int) -> np.ndarray:
    s = np.zeros((rows, cols, seedplant.SUB, seedplant.SUB))
    for u, v in seeds_uv:
        s[int(v), int(u), int(v % 1 * 5), int(u % 1 * 5)] = 1.0
    return s.ravel()


def test_a_rafts_seeds_find_its_plants_among_others_turned_or_not():
    rng = np.random.default_rng(0)
    rows, cols = 8, 12
    rafts = [rng.uniform(0, 1, (150, 2)) * [cols, rows] for _ in range(30)]
    seeds = [seedplant.seed_pattern(r, rows, cols) for r in rafts]
    # Plants where 80% of the seeds were, jostled; every third raft lies turned.
    plants = []
    for k, r in enumerate(rafts):
        kept = r[rng.random(len(r)) < 0.8]
        kept = np.clip(kept + rng.normal(0, 0.05, kept.shape), 0, [cols - 1e-6, rows - 1e-6])
        if k % 3 == 0:
            kept = np.array([cols, rows]) - kept - 1e-6
        plants.append(seedplant.plant_pattern(_shares(kept, rows, cols), rows, cols))
    d = seedplant.distances(seeds, plants)
    assert (d.argmin(1) == np.arange(30)).all()
    for q in (0, 1):
        dist, turned = seedplant.distance(seeds[q], plants[q])
        assert abs(dist - d[q, q]) < 1e-9 and turned == (q % 3 == 0)


def test_no_seeds_or_no_plants_is_no_pattern_and_an_infinite_distance():
    rows, cols = 2, 3
    assert seedplant.seed_pattern(np.zeros((0, 2)), rows, cols) is None
    assert seedplant.seed_pattern(np.array([[-1.0, 0.5], [np.nan, 1.0], [7.0, 1.0]]), rows, cols) is None
    assert seedplant.plant_pattern(np.zeros(rows * cols * 25), rows, cols) is None
    assert seedplant.plant_pattern(np.ones(rows * cols * 25 - 1), rows, cols) is None
    s = seedplant.seed_pattern(np.array([[0.5, 0.5]]), rows, cols)
    own = seedplant.plant_pattern(_shares(np.array([[0.5, 0.5]]), rows, cols), rows, cols)
    d = seedplant.distances([s, None], [None, own])
    assert np.isinf(d[0, 0]) and np.isinf(d[1]).all() and d[0, 1] < 1e-6


def test_the_side_diagnostic_scores_a_farm_and_the_truth_matches_it(small_farm):
    # The committed detectors on a paper-preset farm, rafts cut with their labelled grids.
    from pathlib import Path

    res = seedplant.measure(small_farm, Path(__file__).resolve().parents[2] / "models", progress=False)
    assert res["queries"] >= 10 and res["candidates"] >= res["queries"]
    assert res["true seeds, true plants"]["top1"] >= 90
    assert res["detected seeds, detected plants"]["top1"] >= 80
    assert res["seeds_per_raft"]["detected"] > 0
