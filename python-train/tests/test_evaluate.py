"""`nqr-train eval` fails honestly: a figure over nothing is None, and models that align too few of
a farm's rafts make the command exit 1 after writing what it measured."""

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from nqr_train import evaluate
from nqr_train.cli import main
from nqr_train.evaluate import Aligned, Features, alignment_summary, markdown, misfits, policy, pool, pool_policy, ranks
from nqr_train.sim import config, farm

ROOT = Path(__file__).resolve().parents[2]
MODELS = ROOT / "models"
INF = float("inf")


def _part(single, candidates, multi=None):
    single = np.asarray(single, float)
    return {"single": single, "multi": single if multi is None else np.asarray(multi, float), "candidates": candidates}


def _figures(t: dict) -> list:
    return [t["one_vs_one"], t["mean_percentile"], *t["single"].values(), *t["multi"].values()]


def test_retrieval_over_no_queries_is_none_everywhere():
    t = pool([_part([], 5), _part([], 0)])
    assert t["queries"] == 0 and _figures(t) == [None] * 8


def test_queries_with_no_candidates_are_misses_not_hits():
    r = ranks(np.zeros((3, 0)), np.zeros(3, int))
    assert np.isinf(r).all()
    t = pool([_part(r, 0)])
    assert t["single"] == {"top1": 0.0, "top3": 0.0, "top5": 0.0}  # a real 0 over 3 queries
    assert t["one_vs_one"] is None and t["mean_percentile"] is None  # no wrong candidate to beat


def test_a_true_match_that_was_not_aligned_is_a_miss_among_few_candidates():
    # Ranked last among 1 or 3 candidates it used to be a top-1 / top-5 hit.
    assert np.isinf(ranks(np.array([[INF]]), np.array([0]))).all()
    d = np.array([[0.2, INF, 0.5], [INF, INF, INF]])  # query 0's match not aligned; query 1 not aligned
    assert np.isinf(ranks(d, np.array([1, 2]))).all()
    assert pool([_part(ranks(d, np.array([1, 2])), 3)])["single"]["top5"] == 0.0
    assert list(ranks(np.array([[0.2, INF, 0.5]]), np.array([0]))) == [0.0]  # unaligned rivals lose


def test_one_vs_one_pools_only_farms_with_a_wrong_candidate():
    t = pool([_part([0, 0], 1), _part([0, 2], 3)])
    assert t["queries"] == 4 and t["single"]["top1"] == 75.0
    assert t["one_vs_one"] == 50.0  # (1 + 0) / 2 over the second farm's queries only
    assert pool([_part([], 4), _part([0, 2], 3)]) == {**pool([_part([0, 2], 3)]), "candidates": [4, 3]}


@pytest.fixture(scope="module")
def models():
    return evaluate.Models(MODELS, threads=1)


def _features(queries: int, candidates: int) -> Features:
    rng = np.random.default_rng(0)
    seed = rng.normal(size=(queries, 96, 64)).astype(np.float32)
    grow = rng.normal(size=(candidates, 96, 64)).astype(np.float32)
    return Features(seed, seed[:, ::-1], grow, np.zeros(queries, int), 8, 12)


def test_policy_over_no_candidates_sends_nothing_per_candidate_and_misses(models):
    rows = pool_policy([policy(_features(2, 0), models, [(INF, None)]), policy(_features(0, 3), models, [(INF, None)])])
    assert rows[0]["top1"] == 0.0 and rows[0]["top3"] == 0.0  # two queries, no candidate to find
    assert rows[0]["mean_dims"] is None and rows[0]["bytes_float32"] is None
    assert rows[0]["mean_packets"] == 1.0  # with no rival a query is decided on its first pass, even at alpha = inf
    empty = pool_policy([policy(_features(0, 3), models, [(INF, None)])])[0]
    assert [empty[k] for k in ("mean_packets", "mean_dims", "bytes_float32", "top1", "top3")] == [None] * 5


def test_markdown_prints_n_a_for_figures_over_nothing():
    res = {"data": ["farm"], "models": "models", "model_version": "v", "alignment": alignment_summary([Aligned()])}
    assert res["alignment"]["growing"] == {"rafts": 0, "aligned": 0, "aligned_share": None}
    assert res["alignment"]["box"]["detection_accuracy"] is None
    res["table2_nn"] = {"P22_F16": pool([_part([], 3)])}
    res["table4_nn"] = [{"alpha": INF, "contention": None, "mean_packets": None, "mean_dims": None,
                         "bytes_float32": None, "top1": None, "top3": None}]  # fmt: skip
    res["seeds"] = {"precision": None, "recall": 0.0, "tolerance_px": 3.2, "seeds": 5, "rafts": 1}
    text = markdown(res)
    assert "None" not in text
    assert "| 22 | 16 | n/a | n/a | n/a | n/a | n/a | n/a | n/a | n/a |" in text
    assert "| ∞ | all | n/a | n/a | n/a | n/a | n/a |" in text
    assert "precision n/a, recall 0.0%" in text and "seeding 0 of 0 (n/a)" in text


def _farm_counts(data: str, seeding: tuple[int, int], growing: tuple[int, int]) -> dict:
    return {"alignment": {"farms": [{"data": data, "seeding": {"aligned": seeding[0], "rafts": seeding[1]},
                                     "growing": {"aligned": growing[0], "rafts": growing[1]}}]}}  # fmt: skip


def test_misfits_name_the_farm_the_side_the_counts_and_the_share():
    (line,) = misfits(_farm_counts("/x/y", (40, 40), (0, 40)))
    assert line.startswith("farm /x/y: only 0 of 40 growing rafts aligned (0.0%, minimum 80%)")
    assert "the models do not fit this farm's images" in line and "docs/models.md" in line
    assert misfits(_farm_counts("/x/y", (32, 40), (4, 5))) == []  # exactly the minimum is enough
    assert "no labelled seeding rafts" in misfits(_farm_counts("/x/y", (0, 0), (5, 5)))[0]
    assert misfits(_farm_counts("/x/y", (0, 0), (0, 40)), min_aligned=0) == []  # the check is off
    assert misfits({"table2_gt": {}}) == []  # gt only: the networks aligned nothing to check


def test_min_aligned_is_the_rust_health_constant():
    health = ROOT / "crates" / "nqr-core" / "src" / "health.rs"
    if not health.exists():
        pytest.skip(f"{health} not written yet")
    m = re.search(r"pub const MIN_ALIGNED_SHARE: f64 = ([0-9._eE+-]+);", health.read_text())
    assert m, f"{health}: no `pub const MIN_ALIGNED_SHARE: f64 = ...;`"
    assert float(m.group(1).replace("_", "")) == evaluate.MIN_ALIGNED


def test_min_aligned_out_of_range_is_a_usage_error(tmp_path, capsys):
    assert main(["eval", "--data", str(tmp_path), "--min-aligned", "80"]) == 2
    assert "--min-aligned takes a share from 0 to 1" in capsys.readouterr().err


@pytest.fixture(scope="module")
def noise_farm(tmp_path_factory) -> Path:
    """The smallest farm (easy preset, one grower, one capture) with every seeding and bench image
    replaced by smooth noise of the same size and format: nothing for the models to align."""
    out = tmp_path_factory.mktemp("noise")
    farm.generate(config.preset("easy", growers=1, captures=1, seed=3), out, workers=1, progress=False)
    rng = np.random.default_rng(0)
    images = sorted(out.glob("seeding/*/*.jpg")) + sorted(out.glob("growing/*/*.jpg"))
    assert images
    for p in images:
        h, w = cv2.imread(str(p)).shape[:2]
        coarse = rng.integers(0, 256, (h // 32 + 1, w // 32 + 1, 3), dtype=np.uint8)
        noise = cv2.GaussianBlur(cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC), (0, 0), 8)
        assert cv2.imwrite(str(p), noise)
    return out


def test_eval_fails_loudly_when_the_models_do_not_fit_the_farm(noise_farm, tmp_path, capsys):
    out = tmp_path / "eval.json"
    assert main(["eval", "--data", str(noise_farm), "--models", str(MODELS), "--json", str(out), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert f"farm {noise_farm}: only 0 of" in err and "the models do not fit this farm's images" in err
    res = json.loads(out.read_text())  # written before the failure
    assert res["alignment"]["growing"]["aligned_share"] == 0.0
    for t in res["table2_nn"].values():
        assert t["queries"] > 0
        # Every query is a miss: a real 0 over them (it was 100 where the unaligned match ranked
        # last among few candidates); 1-vs-1 is null only with fewer than two candidates.
        assert t["single"]["top1"] == t["multi"]["top1"] == 0.0
        assert t["one_vs_one"] == (0.0 if min(t["candidates"]) >= 2 else None)
    assert {r["top1"] for r in res["table4_nn"]} == {0.0}
    args = ["eval", "--data", str(noise_farm), "--models", str(MODELS), "--alignment", "nn", "--quiet"]
    assert main([*args, "--min-aligned", "0"]) == 0


def test_eval_refuses_a_farm_of_a_grid_the_models_do_not_serve(tmp_path, capsys):
    out = tmp_path / "farm-6x12"
    farm.generate(config.preset("easy", growers=1, captures=1, seed=4, rows=6), out, workers=1, progress=False)
    assert main(["eval", "--data", str(out), "--models", str(MODELS), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "these models serve 8 x 12 rafts, not" in err and "6 x 12" in err
