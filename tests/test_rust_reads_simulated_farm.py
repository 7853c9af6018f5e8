"""Cross-language: the Rust dataset reader agrees with the Python simulator's farm."""

import json
import subprocess
from pathlib import Path

from nqr_train.farmrun import PROFILE, binary
from nqr_train.sim import config, farm

ROOT = Path(__file__).resolve().parents[1]


def _binary(name: str) -> Path:
    return binary(name, PROFILE)


def test_nqr_seeder_dataset_info_counts_what_the_simulator_wrote(tmp_path):
    cfg = config.preset("paper", growers=3, seed=4, captures=2)
    summary = farm.generate(cfg, tmp_path, workers=1, progress=False)
    out = subprocess.run(
        [_binary("nqr-tools"), "dataset-info", "--data", tmp_path], capture_output=True, text=True, check=True
    )
    info = json.loads(out.stdout)
    assert info["growers"] == 3 and info["seeders"] == 1
    assert info["seeding_images"] == summary["seeding_images"]
    assert info["bench_images"] == summary["bench_images"]
    assert info["labelled_grow_rafts"] == summary["grow_rafts"]
    assert info["grid"] == {"rows": cfg.rows, "cols": cfg.cols}


def test_nqr_seeder_names_the_broken_label_file(tmp_path):
    cfg = config.preset("easy", growers=1, seed=4, captures=1)
    farm.generate(cfg, tmp_path, workers=1, progress=False)
    labels = tmp_path / "labels" / "growing.jsonl"
    labels.write_text(labels.read_text()[:100])
    out = subprocess.run([_binary("nqr-tools"), "dataset-info", "--data", tmp_path], capture_output=True, text=True)
    assert out.returncode == 1
    assert "growing.jsonl" in out.stderr and "line 1" in out.stderr
