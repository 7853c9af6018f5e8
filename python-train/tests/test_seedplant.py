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


def test_soil_contrast_finds_leaves_of_any_colour_and_not_walls_or_soil():
    import cv2

    rng = np.random.default_rng(3)
    px, rows, cols = 40, 3, 4
    for soil, wall, leaf in [((40, 60, 90), (170, 150, 230), (40, 30, 150)),  # red leaf, pink walls
                             ((60, 70, 80), (25, 25, 28), (60, 160, 70)),  # green leaf, black walls
                             ((150, 160, 170), (230, 230, 225), (120, 40, 110))]:  # purple, white  # fmt: skip
        img = np.clip(np.array(soil) + rng.normal(0, 4, (rows * px, cols * px, 3)), 0, 255)
        k = np.arange(rows * px)[:, None] % px, np.arange(cols * px)[None, :] % px
        img[(k[0] < 4) | (k[0] >= px - 4) | (k[1] < 4) | (k[1] >= px - 4)] = wall
        img = img.astype(np.uint8)
        truth = np.zeros(img.shape[:2], np.uint8)
        for c in range(0, rows * cols, 2):  # a leaf in every other cell
            centre = (int((c % cols + 0.5) * px), int((c // cols + 0.5) * px))
            cv2.circle(img, centre, 8, leaf, -1)
            cv2.circle(truth, centre, 8, 1, -1)
        got = seedplant.soil_contrast_mask(img, px)
        assert got[truth > 0].mean() > 0.95, (soil, leaf)
        # The grain's tail past 2 spreads (a few % of soil pixels, scattered) is all.
        assert got[truth == 0].mean() < 0.05, (soil, wall)


def test_margins_decide_the_clear_queries_and_say_null_over_none():
    inf = np.inf
    d = np.array([[0.1, 0.5, 0.6], [0.30, 0.31, 0.9], [inf, inf, inf], [0.2, inf, inf]])
    q, t = np.arange(4), np.array([0, 1, 0, 0])
    got = {m["margin"]: m for m in seedplant.margins(d, q, t, (0.05, 0.5, 0.9))}
    # 0.05: query 0 (gap 0.4, right) and 3 (one candidate: 1 - 0.2, right); query 1 is
    # too close (0.01, and wrong), query 2 has nothing.
    assert got[0.05] == {"margin": 0.05, "decided": 50.0, "right": 100.0}
    assert got[0.5] == {"margin": 0.5, "decided": 25.0, "right": 100.0}
    assert got[0.9]["decided"] == 0.0 and got[0.9]["right"] is None
