"""The whole training path at smoke scale: YAML config -> train -> export (with parity) -> eval."""

import json
from pathlib import Path

import numpy as np
import pytest

from nqr_train.cli import main

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_smoke_config_trains_exports_and_evaluates(tmp_path, capsys):
    farms, out, models = tmp_path / "farms", tmp_path / "run", tmp_path / "models"
    assert (
        main(["train", "--config", str(CONFIGS / "smoke.yaml"), "--out", str(out), "--farms", str(farms), "--quiet"])
        == 0
    )
    rep = json.loads((out / "train.json").read_text())
    assert set(rep["models"]) == {"box", "vertex_S", "vertex_G", "seeds", "seed_count", "plants", "matching",
                                  "ablation"}  # fmt: skip
    assert sum(rep["models"]["seed_count"]["per_count"]) == rep["models"]["seed_count"]["samples"] > 0
    assert main(["export", "--checkpoints", str(out), "--out", str(models)]) == 0
    manifest = json.loads((models / "manifest.json").read_text())
    assert len(manifest["models"]) == 12 and manifest["grower_flops_per_bench"] > 0
    counter = next(m for m in manifest["models"] if m["file"] == "seed_count.onnx")
    assert counter["candidate_threshold"] == 0.001 and counter["crop"] == 24
    seeds = next(m for m in manifest["models"] if m["file"] == "seeds.onnx")
    assert seeds["density"] is True and "seeds per output pixel" in seeds["output"]
    assert manifest["training"]["data_specs"][0]["seed"] == 7  # provenance travels with the models
    farm = next(farms.iterdir())
    res_path = tmp_path / "eval.json"
    # Smoke models (a few steps) align nothing: --min-aligned 0, or the honest check fails the plumbing test.
    assert main(["eval", "--data", str(farm), "--models", str(models), "--json", str(res_path),
                 "--ablation", str(out / "ablation.pt"), "--min-aligned", "0", "--quiet"]) == 0  # fmt: skip
    res = json.loads(res_path.read_text())
    for key in ("alignment", "table2_nn", "table2_gt", "table4_nn", "table4_gt", "seeds"):
        assert key in res
    assert res["seeds"]["counter"] is True
    rows = {(r["alpha"], r["contention"]): r for r in res["table4_gt"]}
    assert rows[("inf", None)]["mean_packets"] == 20.0  # alpha = inf sends every pass
    assert rows[("inf", None)]["mean_dims"] == 10 * 16 + 10 * 128
    assert rows[("-inf", None)]["mean_packets"] == 1.0  # alpha = -inf stops after the first
    paper2 = rows[(0.3, None)]["mean_dims"]
    assert all(r["mean_dims"] <= paper2 for (a, c), r in rows.items() if a == 0.3 and c is not None)


def test_export_merge_replaces_one_model_and_keeps_the_rest(tmp_path, capsys):
    farms, out, models = tmp_path / "farms", tmp_path / "run", tmp_path / "models"
    cfg = tmp_path / "two.yaml"
    cfg.write_text((CONFIGS / "smoke.yaml").read_text().split("  vertex_S:")[0]
                   + "  seeds: {widths: [8, 8, 16], density: true, max_rafts: 2, per_raft: 1, steps: 2, batch: 2}\n"
                   + "  seed_count: {width: 4, max_rafts: 1, candidate_threshold: 0.001, steps: 2, batch: 4}\n"
                   )  # fmt: skip
    assert main(["train", "--config", str(cfg), "--out", str(out), "--farms", str(farms), "--quiet"]) == 0
    (tmp_path / "part").mkdir()
    (tmp_path / "part" / "seed_count.pt").write_bytes((out / "seed_count.pt").read_bytes())
    (out / "seed_count.pt").unlink()
    assert main(["export", "--checkpoints", str(out), "--out", str(models)]) == 0
    before = json.loads((models / "manifest.json").read_text())
    assert {m["file"] for m in before["models"]} == {"box.onnx", "seeds.onnx"}
    assert main(["export", "--checkpoints", str(tmp_path / "part"), "--out", str(models), "--merge"]) == 0
    after = json.loads((models / "manifest.json").read_text())
    assert {m["file"]: m["sha256"] for m in after["models"] if m["file"] != "seed_count.onnx"} == {
        m["file"]: m["sha256"] for m in before["models"]
    }
    assert after["updates"][0]["files"] == ["seed_count.onnx"] and after["training"] == before["training"]
    assert main(["export", "--checkpoints", str(tmp_path / "part"), "--out", str(models), "--merge"]) == 0
    again = json.loads((models / "manifest.json").read_text())
    assert len(again["updates"]) == 1  # the same file again replaces its earlier update
    with np.load(models / "testvectors" / "keypoints.npz") as z:
        assert {"box_image", "seeds_heatmaps", "seed_count_counts"} <= set(z.files)


def test_train_refuses_a_bad_config(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("data: {train: []}\nmodels: {boxx: {}}\n")
    assert main(["train", "--config", str(bad), "--out", str(tmp_path / "o")]) == 1
    assert "unknown model(s) ['boxx']" in capsys.readouterr().err


@pytest.mark.parametrize("text", ["models: [", "- 1\n- 2\n"])
def test_train_names_the_file_of_unreadable_yaml(tmp_path, capsys, text):
    bad = tmp_path / "bad.yaml"
    bad.write_text(text)
    assert main(["train", "--config", str(bad), "--out", str(tmp_path / "o")]) == 1
    assert str(bad) in capsys.readouterr().err
