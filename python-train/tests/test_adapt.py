"""Adaptation: pseudo-pairs are mutual, one to one, in the germination window, most confident first;
`nqr-train adapt` runs on a farm without truth and ships a model set that says what it was adapted on."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from nqr_train.adapt import Cut, allowed_pairs, join_cuts, join_truths, select_pairs
from nqr_train.cli import main
from nqr_train.models.matching import Side
from nqr_train.sim import config, farm

MODELS = Path(__file__).resolve().parents[2] / "models"


def test_pairs_are_mutual_best_in_the_window_and_ranked_by_margin():
    d = np.array([
        [0.1, 0.9, 0.9],  # s0 -> g0, margin 0.8
        [0.2, 0.5, 0.9],  # s1 -> g0 too, but g0 prefers s0: not mutual
        [0.9, 0.9, 0.3],  # s2 -> g2, margin 0.6
        [0.9, 0.4, 0.45],  # s3 -> g1, margin 0.05
    ])  # fmt: skip
    allowed = np.ones_like(d, bool)
    s, g, m = select_pairs(d, allowed, share=1.0)
    assert s.tolist() == [0, 2, 3] and g.tolist() == [0, 2, 1]
    assert np.all(np.diff(m) <= 0)
    s, g, _ = select_pairs(d, allowed, share=0.5)  # half of S: the two most confident
    assert s.tolist() == [0, 2]
    allowed[0, 0] = False  # g0 cannot have come from s0 (seeded out of the window)
    s, g, _ = select_pairs(d, allowed, share=1.0)
    assert (1, 0) in zip(s.tolist(), g.tolist(), strict=True) and 0 not in s.tolist()
    s, g, _ = select_pairs(np.zeros((0, 3)), np.zeros((0, 3), bool), 1.0)
    assert len(s) == 0


def _cut(seeding_days: list[float], growing_days: list[float], growers: list[int]) -> Cut:
    found = {"seeding": {"images": 1, "found": 1, "fitted": 1}, "growing": {"images": 1, "found": 1, "fitted": 1}}
    S, G = len(seeding_days), len(growing_days)
    return Cut(np.zeros((S, 2, 2, 3), np.uint8), [f"s{i}" for i in range(S)], np.array(seeding_days),
               np.zeros((G, 2, 2, 3), np.uint8), [f"g{i}#0" for i in range(G)], np.array(growing_days),
               np.array(growers), [np.zeros(2)] * G, found)  # fmt: skip


def test_joined_farms_never_pair_across_farms_though_their_clocks_overlap():
    a, b = _cut([0.0, 1.0], [10.0, 10.0, 11.0], [0, 0, 1]), _cut([0.5], [10.5, 30.0], [0, 1])
    both = join_cuts([a, b])
    assert both.seeding.shape[0] == 3 and both.growing.shape[0] == 5
    assert both.grower_of.tolist() == [0, 0, 1, 2, 3]  # growers numbered apart
    assert len(set(both.growing_ids)) == 5 and both.found["seeding"]["images"] == 2
    allowed = allowed_pairs(both, (7.0, 14.0))
    assert allowed.tolist() == [
        [True, True, True, False, False],
        [True, True, True, False, False],
        [False, False, False, True, False],  # b's seeding raft: b's grow raft in the window only
    ]
    assert allowed_pairs(a, (7.0, 14.0)).all()  # one farm: the window alone
    truth = join_truths([a, b], [np.array([2, -1]), np.array([0])])
    assert truth.tolist() == [2, -1, 3]
    assert join_truths([a, b], [None, np.array([1])]).tolist() == [-1, -1, 4]
    assert join_truths([a, b], [None, None]) is None


@pytest.fixture(scope="module")
def farm_without_truth(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("adapt")
    data = root / "farm"
    farm.generate(config.preset("paper", growers=3, seed=31, captures=1), data, workers=1, progress=False)
    blind = root / "blind"
    shutil.copytree(data, blind)
    shutil.rmtree(blind / "truth")
    shutil.rmtree(blind / "labels")
    base = root / "base"
    base.mkdir()
    torch.manual_seed(0)
    s, g = Side(), Side()
    torch.save({"seed": s.state_dict(), "grow": g.state_dict(), "conf": s.conf}, base / "matching.pt")
    return data, blind, base


def test_adapt_needs_no_labels_no_truth_and_says_what_it_adapted_on(farm_without_truth, tmp_path, capsys):
    _, blind, base = farm_without_truth
    out = tmp_path / "adapted"
    args = ["adapt", "--data", str(blind), "--base", str(base), "--models", str(MODELS), "--out", str(out),
            "--rounds", "1", "--match-steps", "3", "--germination-days", "0", "30", "--quiet"]  # fmt: skip
    assert main(args) == 0
    rep = json.loads((out / "adapt.json").read_text())
    assert rep["labels"]["images"] == 0 and rep["cut"]["seeding"]["fitted"] > 0
    first = rep["matching"]["rounds"][0]
    assert first["pairs"] > 0 and "pair_precision" not in first  # no truth: nothing to score against
    manifest = json.loads((out / "manifest.json").read_text())
    update = manifest["updates"][-1]
    assert update["adapted"]["hand_matched_pairs"] == 0 and update["adapted"]["on"] == str(blind)
    assert "matching_G_patches.onnx" in update["files"] and "box.onnx" not in update["files"]
    assert main(["eval", "--data", str(farm_without_truth[0]), "--models", str(out), "--alignment", "nn",
                 "--min-aligned", "0", "--quiet"]) == 0  # fmt: skip


def test_adapt_with_truth_reports_pseudo_pair_precision(farm_without_truth, tmp_path):
    data, _, base = farm_without_truth
    out = tmp_path / "adapted"
    args = ["adapt", "--data", str(data), "--base", str(base), "--models", str(MODELS), "--out", str(out),
            "--rounds", "1", "--match-steps", "2", "--germination-days", "0", "30", "--quiet"]  # fmt: skip
    assert main(args) == 0
    first = json.loads((out / "adapt.json").read_text())["matching"]["rounds"][0]
    assert 0.0 <= first["pair_precision"] <= 1.0 and first["queries"] > 0


def test_adapt_with_labels_needs_the_alignment_checkpoints(farm_without_truth, tmp_path, capsys):
    data, _, base = farm_without_truth
    args = ["adapt", "--data", str(data), "--base", str(base), "--models", str(MODELS), "--out",
            str(tmp_path / "x"), "--labels", "4", "--quiet"]  # fmt: skip
    assert main(args) == 1
    assert "no box.pt" in capsys.readouterr().err


def test_adapt_with_labels_on_a_farm_with_none_says_to_label_some(farm_without_truth, tmp_path, capsys):
    _, blind, base = farm_without_truth
    out = tmp_path / "x"
    args = ["adapt", "--data", str(blind), "--base", str(base), "--models", str(MODELS), "--out", str(out),
            "--labels", "4", "--quiet"]  # fmt: skip
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "no labelled images" in err and f"nqr-train label --data {blind}" in err, err
    assert not out.exists()


def test_any_farm_scores_zero_shot_and_refuses_to_score_on_the_adaptation_farm(farm_without_truth, tmp_path, capsys):
    data, _, base = farm_without_truth
    out = tmp_path / "any"
    assert main(["any-farm", "--models", str(MODELS), "--score", str(data), "--out", str(out)]) == 0
    row = json.loads((out / "any-farm.json").read_text())["zero_shot"][0]
    assert row["queries"] > 0 and row["growing_aligned"] > 0.5
    assert main(["any-farm", "--models", str(MODELS), "--score", str(data), "--adapt-farm", str(data),
                 "--base", str(base), "--base-models", str(MODELS), "--out", str(out)]) == 2  # fmt: skip
    assert "also a scoring farm" in capsys.readouterr().err


def _keypoint_checkpoint(path: Path, kind: str, heatmaps: int, density: bool = False, **conf) -> None:
    from nqr_train.models.keypoints import KeypointNet

    net = KeypointNet((4, 8, 8), heatmaps, density)
    full = {"widths": [4, 8, 8], "heatmaps": heatmaps, "density": density, "rows": 8, "cols": 12, "border": 0.375}
    torch.save({"kind": kind, "conf": {**full, **conf}, "state": net.state_dict()}, path / f"{kind}.pt")


def test_adapt_with_seed_labels_tunes_the_seed_detector_on_those_images_only(farm_without_truth, tmp_path):
    from nqr_train import align

    data, _, _ = farm_without_truth
    base = tmp_path / "base"
    base.mkdir()
    _keypoint_checkpoint(base, "box", align.BOX_HEATMAPS, box_scale=4)
    for side, ppc in (("S", 24), ("G", 12)):
        _keypoint_checkpoint(base, f"vertex_{side}", 1, crop_ppc=ppc)
    _keypoint_checkpoint(base, "seeds", 1, density=True, cell_px=32, window=64)
    out = tmp_path / "adapted"
    args = ["adapt", "--data", str(data), "--base", str(base), "--models", str(MODELS), "--out", str(out),
            "--labels", "4", "--seed-labels", "1", "--rounds", "0", "--align-steps", "2", "--quiet"]  # fmt: skip
    assert main(args) == 0
    rep = json.loads((out / "adapt.json").read_text())
    assert rep["labels"]["seed_images"] == 1 and rep["labels"]["seeds"] > 0
    assert rep["alignment"]["seeds"]["fine_tuned"] and rep["matching"] is None  # 0 rounds: no self-training
    view = [json.loads(x) for x in (out / "labelled-view" / "labels" / "seeding.jsonl").read_text().splitlines()]
    assert [bool(v["seeds"]) for v in view] == [True, False]  # the second seeding image's seeds are not labelled
    # Two training steps from random weights fit no raft: the guard ships the base set's
    # alignment networks, which fit this farm, and the manifest says only the seeds were adapted.
    guard = rep["alignment_guard"]
    assert guard["kept_base"] == ["box", "vertex_S", "vertex_G"]
    assert guard["fitted"]["tuned/tuned/tuned"] == {"seeding": 0, "growing": 0}
    assert guard["fitted"]["base/base/base"]["seeding"] > 0 and guard["fitted"]["base/base/base"]["growing"] > 0
    for kind in ("box", "vertex_S", "vertex_G"):
        assert (out / f"{kind}.onnx").read_bytes() == (MODELS / f"{kind}.onnx").read_bytes()
    update = json.loads((out / "manifest.json").read_text())["updates"][-1]
    assert update["files"] == ["seeds.onnx"] and update["adapted"]["networks"] == ["seeds"]
    assert update["adapted"]["seed_labelled_images"] == 1 and update["adapted"]["hand_matched_pairs"] == 0
    too_many = args[:-7] + ["--seed-labels", "3", "--rounds", "0", "--align-steps", "2", "--quiet"]
    assert main(too_many) == 1  # 4 labels are 2 seeding images


def test_the_guard_keeps_each_alignment_network_that_fits_more_rafts():
    from nqr_train.adapt import GUARD_MIXES, choose_alignment

    def fitted(table):  # mix -> (seeding, growing)
        return {m: {"seeding": s, "growing": g} for m, (s, g) in zip(GUARD_MIXES, table, strict=True)}

    # mixes: tuned/tuned/tuned, base/base/base, tuned/base/base, base/tuned/tuned
    # The fine-tuned vertex_S fits fewer seeding rafts; the rest gained.
    assert choose_alignment(fitted([(440, 478), (485, 460), (486, 461), (441, 470)])) == {
        "box": "tuned", "vertex_S": "base", "vertex_G": "tuned"}  # fmt: skip
    # The fine-tuned box network loses more on the seeding side than it gains on the growing side.
    assert choose_alignment(fitted([(300, 470), (485, 460), (300, 460), (480, 470)])) == {
        "box": "base", "vertex_S": "base", "vertex_G": "tuned"}  # fmt: skip
    # Ties keep what the labels taught.
    assert set(choose_alignment(fitted([(10, 10)] * 4)).values()) == {"tuned"}


def test_fused_distance_puts_both_on_one_scale_and_falls_back_to_the_codes():
    from nqr_train.adapt import fused

    codes = np.array([[1.0, 2.0, 3.0], [10.0, 20.0, 30.0]])  # codes' scale: tens
    sp = np.array([[0.3, 0.1, 0.2], [np.inf, np.inf, np.inf]])  # the second raft has no seed pattern
    allowed = np.ones_like(codes, bool)
    f = fused(codes, sp, allowed)
    assert np.isfinite(f).all()
    assert f[1].argmin() == 0  # no seed-plant pattern: the codes decide
    assert f[0].argmin() == 1 or f[0].argmin() == 0  # both counted, neither swamped
    assert fused(codes, np.full_like(codes, np.inf), allowed).argmin(1).tolist() == [0, 0]


def test_a_side_agrees_where_it_alone_ranks_the_pair_first_in_the_window():
    from nqr_train.adapt import agreement

    codes = np.array([[0.2, 0.5, 0.6, 0.1], [0.3, 0.1, 0.9, 0.9]])
    seeds = np.array([[0.9, 0.1, np.inf, 0.0], [0.5, 0.4, 0.2, 0.2]])
    allowed = np.array([[1, 1, 1, 0], [1, 1, 1, 1]], bool)  # raft 3 outside raft 0's window
    got = agreement(codes, seeds, allowed, np.array([0, 0, 0, 1]), np.array([0, 1, 2, 2]))
    # (0, 2) has no seed-plant distance: left out; (1, 2) ties the seeds' best.
    assert got.tolist() == [[True, False], [False, True], [False, True]]


def test_adapt_pairs_from_seed_plant_are_right_where_seed_plant_matching_is(farm_without_truth, tmp_path):
    data, _, base = farm_without_truth  # a paper farm: the committed seed detector's own look
    out = tmp_path / "adapted"
    args = ["adapt", "--data", str(data), "--base", str(base), "--models", str(MODELS), "--out", str(out),
            "--rounds", "1", "--match-steps", "2", "--pairs-from", "seed-plant", "--germination-days", "0", "30",
            "--quiet"]  # fmt: skip
    assert main(args) == 0
    rep = json.loads((out / "adapt.json").read_text())
    first, last = rep["matching"]["rounds"]
    assert first["seed_plant"]["top1"] >= 80.0 and first["pairs"] > 0
    assert first["pair_precision"] >= 0.8  # a random base's codes would be right about 1 time in 30
    assert "fused" in last and rep["conf"]["pairs_from"] == "seed-plant"
    with pytest.raises(SystemExit):  # argparse: not a choice
        main(args[:-3] + ["--pairs-from", "plants", "--quiet"])


def test_the_shipped_wild_set_adapts_from_its_own_checkpoints(farm_without_truth, tmp_path):
    wild = MODELS.parent / "models-wild"
    data, _, _ = farm_without_truth
    out = tmp_path / "adapted"
    args = ["adapt", "--data", str(data), "--base", str(wild / "checkpoints"), "--models", str(wild),
            "--out", str(out), "--labels", "4", "--seed-labels", "1", "--align-steps", "2", "--rounds", "1",
            "--match-steps", "2", "--germination-days", "0", "30", "--quiet"]  # fmt: skip
    assert main(args) == 0
    rep = json.loads((out / "adapt.json").read_text())
    # The wild networks find and fit this farm's rafts before and after two steps.
    assert rep["alignment_guard"]["fitted"]["base/base/base"]["seeding"] > 0
    assert rep["matching"]["rounds"][0]["pairs"] > 0
    update = json.loads((out / "manifest.json").read_text())["updates"][-1]
    assert update["adapted"]["on"] == str(data) and update["adapted"]["hand_matched_pairs"] == 0


def test_labelled_benches_of_later_captures_count_when_the_first_are_too_few(small_farm, tmp_path):
    """A farm that labelled some benches at a later capture, not the first: adaptation
    fine-tunes on those too instead of seeing no bench label."""
    import os

    from nqr_train.adapt import labelled_view
    from nqr_train.dataset import Farm

    src = tmp_path / "farm"
    src.mkdir()
    for name in ("farm.json", "cameras", "seeding", "growing"):
        os.symlink(small_farm / name, src / name)
    (src / "labels").mkdir()
    shutil.copy(small_farm / "labels" / "seeding.jsonl", src / "labels")
    later = [lab for lab in Farm.open(small_farm).growing_labels() if lab["capture"] == 1][:3]
    (src / "labels" / "growing.jsonl").write_text("".join(json.dumps(x) + "\n" for x in later))
    got = labelled_view(Farm.open(src), 10, 0, tmp_path / "view")
    assert (got["seeding_images"], got["bench_images"]) == (5, 3), got
    assert [lab["image"] for lab in Farm.open(tmp_path / "view").growing_labels()] == [x["image"] for x in later]
