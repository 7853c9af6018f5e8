"""Cross-language: Rust (nqr_core::camera + align, Debian's OpenCV) cuts normalized rafts
from the labelled grid like the Python reference (nqr_train.align, opencv-python)."""

import json
import subprocess

import cv2
import numpy as np
from test_rust_reads_simulated_farm import _binary

from nqr_train import align
from nqr_train.dataset import Farm
from nqr_train.sim import config, farm


def test_normalized_rafts_agree_with_python(tmp_path):
    data, out = tmp_path / "farm", tmp_path / "rust"
    farm.generate(config.preset("paper", growers=2, seed=9, captures=1), data, workers=1, progress=False)
    res = subprocess.run(
        [_binary("nqr-tools"), "normalize", "--data", data, "--out", out], capture_output=True, text=True, check=True
    )
    f = Farm.open(data)
    n_grow = sum(len(lab["rafts"]) for lab in f.growing_labels())
    assert json.loads(res.stdout)["rafts"] == len(f.seeding_labels()) + n_grow
    diffs = []
    cases = [(lab, lab, out / "seeding" / f"{lab['raft'].replace('/', '_')}.png") for lab in f.seeding_labels()[:3]]
    cases += [
        (lab, r, out / "growing" / f"{lab['robot']}_{r['slot']}_c0.png")
        for lab in f.growing_labels()
        for r in lab["rafts"]
    ]
    for lab, r, png in cases:
        lens = align.Lens.from_calibration(f.camera(lab["robot"]))
        H = align.raft_from_label_vertices(lens, np.array(r["vertices"]), f.rows, f.cols)
        want = align.normalize(f.image(lab["image"]), lens, H, f.rows, f.cols, 32).astype(float)
        got = cv2.imread(str(png), cv2.IMREAD_COLOR).astype(float)
        assert got.shape == want.shape == (f.rows * 32, f.cols * 32, 3)
        diffs.append(np.abs(got - want).mean())
    # Same lens model and bilinear remap; OpenCV 4.6 (Debian) vs 5.1 (PyPI) and float32 vs
    # float64 maps differ in the last bits of the sampling position.
    print("mean abs difference per raft:", diffs)
    assert max(diffs) < 0.5, diffs
