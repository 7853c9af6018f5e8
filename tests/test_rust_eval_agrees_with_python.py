"""Cross-language: `nqr-seeder eval` (the whole Rust pipeline and nqr_core::policy) scores a
farm like `nqr-train eval` (the Python reference) with the committed models."""

import json
import subprocess
from pathlib import Path

from test_rust_reads_simulated_farm import _binary

from nqr_train import evaluate
from nqr_train.sim import config, farm

MODELS = Path(__file__).resolve().parents[1] / "models"


def test_rust_eval_agrees_with_python(tmp_path):
    data = tmp_path / "farm"
    farm.generate(config.preset("paper", growers=4, seed=31, captures=1), data, workers=1, progress=False)
    out = subprocess.run(
        [_binary("nqr-tools"), "eval", "--data", data, "--models", MODELS, "--json", "-"],
        capture_output=True,
        text=True,
        check=True,
    )
    rust = json.loads(out.stdout)
    py = evaluate.evaluate([data], MODELS, modes=("nn",), progress=False)
    one = 100.0 / rust["queries"] + 0.05  # one query, in points
    assert rust["queries"] == py["table2_nn"]["P22_F128"]["queries"] >= 10
    for f in ("F16", "F128"):
        r, p = rust["table2"][f], py["table2_nn"][f"P22_{f}"]
        # A single pass ranks on distances the two pipelines' rafts move by ~1e-3 (0.2 gray
        # levels apart): up to two queries may flip there; averaging 10 passes settles them.
        for mode, tol in (("single", 2 * one), ("multi", one)):
            for k in ("top1", "top3", "top5"):
                assert abs(r[mode][k] - p[mode][k]) <= tol, (f, mode, k, r[mode][k], p[mode][k])
    for r, p in zip(rust["table4"], py["table4_nn"], strict=True):
        tol = 2 * one if r["alpha"] == "-inf" else one  # alpha = -inf decides on a single pass
        assert abs(r["top1"] - p["top1"]) <= tol and abs(r["top3"] - p["top3"]) <= tol, (r, p)
        # Floats sent agree up to one query stopping at another pass: its margin sat at alpha,
        # and the two pipelines' rafts differ by ~0.2 gray levels, their distances by ~1e-3.
        assert abs(r["floats_per_candidate"] - p["mean_dims"]) <= 1440 / rust["queries"] + 1, (r, p)
    for key in (
        "top1",
        "top3",
        "top5",
        "one_vs_one",
        "bytes_per_grow_raft",
        "packets_per_grow_raft",
        "stage_median_ms",
    ):
        assert key in rust
