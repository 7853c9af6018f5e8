"""Seeds per detector peak, from the density channel or the seed counter: the same rules
as nqr-seeder's (crates/nqr-seeder/src/seeds.rs has the same cases)."""

import json
import shutil
from pathlib import Path

import numpy as np

from nqr_train import align, operating_point
from nqr_train.cli import main
from nqr_train.seeds import (
    CROP,
    counted_seed_points,
    crops,
    most_likely,
    owners,
    place,
    seed_points,
    seeds_per_peak,
)

MODELS = Path(__file__).resolve().parents[2] / "models"


def test_a_peak_counts_the_density_nearest_to_it():
    out = np.zeros((4, 12, 12), np.float32)
    # Three seeds on one another at (3, 3), one alone at (8, 8).
    out[3, 3, 3], out[3, 3, 4], out[3, 4, 4] = 2.0, 0.6, 0.4
    out[3, 8, 8], out[3, 7, 7] = 0.7, 0.3
    out[3, 5, 5] = -0.5  # negative density is no seed
    rc = np.array([[3, 3], [8, 8]])
    assert seeds_per_peak(out, rc).tolist() == [3, 1]
    # A pixel as near to both peaks counts for the first.
    out2 = np.zeros((4, 12, 12), np.float32)
    out2[3, 5, 5] = 2.0
    assert seeds_per_peak(out2, np.array([[3, 5], [7, 5]])).tolist() == [2, 1]
    # Without a density channel every peak is one seed.
    assert seeds_per_peak(out[:3], rc).tolist() == [1, 1]


def test_a_pile_spreads_over_its_density():
    # The case of nqr-seeder's `a_pile_spreads_over_its_density`: three seeds on the
    # peak at output (3, 3), one pixel-pair right and one down; a lone peak at (9, 9).
    out = np.zeros((4, 12, 12), np.float32)
    out[0, 3, 3] = out[0, 9, 9] = 4.0
    out[1, 9, 9] = 0.25  # sub-pixel offset of the lone peak
    out[3, 3, 3] = out[3, 3, 5] = out[3, 5, 3] = 1.0
    out[3, 9, 9] = 0.9
    pts = seed_points(out, 0.5)
    want = [(6.5, 6.5), (10.5, 6.5), (6.5, 10.5), (19.0, 18.5)]
    np.testing.assert_allclose(pts, want, atol=1e-3)


def test_a_crop_is_centred_on_its_peak_and_repeats_the_edge():
    # The case of nqr-seeder's `a_crop_is_centred_on_its_peak_and_repeats_the_edge`:
    # image channels hold row, column and 7; seed logit 0; density 100 * row + column.
    h, w = 20, 30
    ys, xs = np.mgrid[0:h, 0:w]
    image = np.stack([ys, xs, np.full_like(ys, 7)], -1).astype(np.float32)
    out = np.zeros((4, h // 2, w // 2), np.float32)
    i, j = np.mgrid[0 : h // 2, 0 : w // 2]
    out[3] = 100 * i + j
    x = crops(image, out, np.array([[0, 1], [9, 14]]))  # (row, col)
    assert x.shape == (2, CROP, CROP, 5)
    assert x[0, 0, 0, 0] == 0 and x[0, 11, 9, 0] == 0 and x[0, 11, 9, 1] == 0
    assert x[0, 23, 23, 0] == 12 and x[0, 23, 23, 1] == 14 and x[0, 5, 5, 2] == 7
    assert x[0, 10, 10, 3] == 0 and x[0, 11, 9, 3] == 0.5 and x[0, 23, 23, 4] == 607
    assert x[1, 0, 0, 0] == 7 and x[1, 0, 0, 4] == 308
    assert x[1, 23, 23, 0] == 19 and x[1, 23, 23, 1] == 29 and x[1, 23, 23, 4] == 0
    assert x[1, 12, 12, 4] == 914


def test_a_peak_counted_zero_gives_no_seed():
    out = np.zeros((4, 12, 12), np.float32)
    out[3, 3, 3] = out[3, 3, 5] = 1.0
    rc = np.array([[3, 3], [9, 9], [2, 9]])
    det = align.to_input(rc[:, ::-1].astype(np.float64))
    pts = place(out, det, rc, owners(rc, (12, 12)), np.array([2, 0, 1]))
    np.testing.assert_allclose(pts, [(6.5, 6.5), (10.5, 6.5), (18.5, 4.5)], atol=1e-3)


def test_counted_points_take_the_counter_s_most_likely_count():
    out = np.full((4, 12, 12), -9.0, np.float32)
    out[1:] = 0.0  # offsets, density
    out[0, 3, 3] = out[0, 9, 9] = 1.0  # two candidates at 0.25
    raft = np.zeros((24, 24, 3), np.uint8)
    seen = []

    def counter(x):
        seen.append(x.shape)
        return np.array([[0.0, 1.0, 1.0, 0, 0], [2.0, 0, 0, 0, 0]])  # ties to the smaller; then 0

    pts = counted_seed_points(out, raft, counter, 0.25)
    assert seen == [(2, CROP, CROP, 5)]
    np.testing.assert_allclose(pts, [(6.5, 6.5)])


def test_the_pile_bias_favours_counts_of_two_and_more():
    # the same case as most_likely's test in nqr-seeder's seeds.rs
    logits = np.array([[0.1, 2.0, 2.0, 0.0, 0.0], [3.0, 1.0, 0.0, 0.0, 0.0]], np.float32)
    assert most_likely(logits).tolist() == [1, 0]
    assert most_likely(logits, 0.5).tolist() == [2, 0]
    assert most_likely(logits, -3.0).tolist() == [1, 0]


def test_seed_bias_picks_the_best_balance_and_writes_it_once(small_farm, tmp_path):
    models = tmp_path / "models"
    models.mkdir()
    for f in ("manifest.json", "seeds.onnx", "seed_count.onnx"):
        shutil.copy(MODELS / f, models / f)
    res_path = tmp_path / "bias.json"
    args = ["seed-bias", "--data", str(small_farm), "--models", str(models), "--rafts", "2", "--quiet"]
    assert main([*args, "--write", "--json", str(res_path)]) == 0
    res = json.loads(res_path.read_text())
    assert [r["pile_bias"] for r in res["table"]] == list(operating_point.BIASES)
    assert res["table"][0]["seeds"] > 100
    best = max(min(r["precision"], r["recall"]) for r in res["table"])
    assert min(res["chosen"]["precision"], res["chosen"]["recall"]) == best
    assert main([*args, "--write"]) == 0  # a second choice replaces the first
    manifest = json.loads((models / "manifest.json").read_text())
    counter = next(e for e in manifest["models"] if e["file"] == "seed_count.onnx")
    assert counter["pile_bias"] == res["chosen"]["pile_bias"]
    assert sum("operating_point" in u for u in manifest["updates"]) == 1
    assert main([*args[:5], "--rafts", "0"]) == 2  # --rafts must be at least 1
