"""Cross-language: the Rust alignment (nqr_core::align with the committed models through
`ort`, Debian's OpenCV) finds the same rafts and grids as the Python reference."""

import json
import subprocess
from pathlib import Path

import numpy as np
from test_rust_reads_simulated_farm import _binary

from nqr_train import align
from nqr_train.dataset import Farm
from nqr_train.evaluate import Models
from nqr_train.sim import config, farm

MODELS = Path(__file__).resolve().parents[1] / "models"


def test_rust_and_python_align_the_same_rafts(tmp_path):
    data = tmp_path / "farm"
    farm.generate(config.preset("paper", growers=3, seed=21, captures=1), data, workers=1, progress=False)
    res = subprocess.run(
        [_binary("nqr-tools"), "align", "--data", data, "--models", MODELS],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    rust = json.loads(res.stdout)
    f, models = Farm.open(data), Models(MODELS)
    conf = align.AlignConf(box_scale=int(models.conf("box")["box_scale"]))
    geo = {s: align.CropGeometry(f.rows, f.cols, int(models.conf(f"vertex_{s}")["crop_ppc"])) for s in "SG"}
    labels = {lab["image"]: (lab["robot"], "S", 1) for lab in f.seeding_labels()}
    labels.update({lab["image"]: (lab["robot"], "G", 10) for lab in f.growing_labels()})
    assert len(rust) == len(f.seeding_labels()) + 3  # every seeding image and each grower's first bench image
    worst, worst_mean, rafts = 0.0, 0.0, {"S": 0, "G": 0}
    for image, fits in rust.items():
        robot, side, most = labels[image]
        lens = align.Lens.from_calibration(f.camera(robot))
        py = align.align_image(
            f.image(image),
            lens,
            models.keypoint("box"),
            models.keypoint(f"vertex_{side}"),
            geo[side],
            0.375,
            conf,
            most,
        )
        assert len(py) == len(fits), image
        for p in py:
            assert p.ok, p.reason
            # Same raft in Rust (either 180° reading), its grid within a fraction of a pixel.
            diffs = [
                np.linalg.norm(v - p.vertices, axis=1)
                for r in fits
                if r["vertices"]
                for v in (np.array(r["vertices"]), np.array(r["vertices"])[::-1])
            ]
            best = min(diffs, key=np.mean)
            worst, worst_mean = max(worst, best.max()), max(worst_mean, best.mean())
            rafts[side] += 1
    print(f"{rafts} rafts, vertex difference: largest {worst:.4f} px, largest raft mean {worst_mean:.4f} px")
    # Peaks agree to ~1e-5 px; a vertex that sits on the RANSAC threshold can fall on either
    # side of it (OpenCV 4.6 here, 5.1 in Python), which moves the least-squares refit by up
    # to a few tenths of a pixel on average (0.06 to 0.35 px measured): 0.02 cell at 24 px a
    # cell. The grid's far corner moves most: 1.7 px (0.07 cell) on a raft of this farm that
    # the box network missed and the bench guess found, 116 vertices agreeing in Rust, 115 here.
    assert rafts["S"] >= 10 and rafts["G"] >= 5 and worst_mean < 0.5 and worst < 2.5
