"""`nqr-seeder growth` on a small simulated farm: the report is complete, and its truth
figures (true seeds, true plant cover) equal the same statistics computed here in numpy
from the simulator's files — the npz reader, the sub-patch rule and eq. 17 agree."""

import csv
import json
import subprocess
from pathlib import Path

import numpy as np
from test_rust_reads_simulated_farm import _binary

from nqr_train.dataset import Farm
from nqr_train.sim import config, farm

MODELS = Path(__file__).resolve().parents[1] / "models"


def test_growth_report_and_its_truth(tmp_path):
    data = tmp_path / "farm"
    farm.generate(config.preset("paper", growers=3, seed=5, captures=3), data, workers=1, progress=False)
    out = tmp_path / "growth"
    subprocess.run(
        [_binary("nqr-seeder"), "growth", "--data", data, "--models", MODELS, "--out", out],
        check=True, capture_output=True, text=True,
    )  # fmt: skip
    res = json.loads((out / "growth.json").read_text())
    for k in ("center_mean_growth", "edge_mean_growth", "edge_seed_share", "edge_growth_share",
              "truth_center_mean_growth", "truth_edge_mean_growth"):  # fmt: skip
        assert isinstance(res[k], float), k
    assert res["estimate"]["seeds"] > 100 and res["seed_detector"]["precision"] > 90
    # The committed models have the plant network: MOG2 is gated by it, and its own
    # figure is reported beside MOG2 and excess green.
    assert res["measure"] == "MOG2 gated by plant pixels (plants.onnx or excess green)"
    assert res["plant_net"]["seeds"] == res["estimate"]["seeds"]
    assert 0 < res["growth_mean_abs_error"]["plant_net"] < 1
    rows = list(csv.DictReader((out / "seeds.csv").open()))
    assert len(rows) == res["estimate"]["seeds"]
    assert (out / "growth.png").stat().st_size > 1000 and "| true seeds" in (out / "growth.md").read_text()

    # The truth, independently.
    f = Farm.open(data)
    z = np.load(data / "truth" / "growth.npz")
    cover = {g: c.astype(np.float64).mean(axis=0) for g, c in zip(z["grow_raft"], z["coverage"], strict=True)}
    link = {p["seeding"]: f"{p['grower']}/{p['slot']}" for p in f.correspondence()["pairs"]}
    centre, edge = [], []
    for lab in f.seeding_labels():
        g = link.get(lab["raft"])
        if g is None or g not in cover:
            continue
        for _, _, u, v in lab["seeds"]:
            if not (0 <= u < f.cols and 0 <= v < f.rows):
                continue
            i, j = min(int(5 * (v % 1)), 4), min(int(5 * (u % 1)), 4)
            h = cover[g][int(v), int(u), i, j]
            (centre if abs(i - 2) + abs(j - 2) <= 1 else edge).append(h)
    assert abs(res["truth_center_mean_growth"] - np.mean(centre)) < 1e-3
    assert abs(res["truth_edge_mean_growth"] - np.mean(edge)) < 1e-3
    assert res["truth"]["seeds"] == len(centre) + len(edge)

    # Per crop, at the detected seeds (seeds.csv): the report's MOG2 and true-cover means.
    crops = json.loads((data / "truth" / "params.json").read_text())["raft_types"]
    per: dict[str, dict[str, list]] = {}
    for r in rows:
        g = r["grow_raft"]
        if g not in cover:
            continue
        cell = int(r["cell"])
        t = cover[g][cell // f.cols, cell % f.cols, int(r["i"]), int(r["j"])]
        side = "center" if int(r["r"]) <= 1 else "edge"
        d = per.setdefault(crops[r["seeding_raft"]], {})
        d.setdefault(f"truth_{side}", []).append(t)
        d.setdefault(f"mog2_{side}", []).append(float(r["growth_mog2"]))
        d.setdefault(f"plant-net_{side}", []).append(float(r["growth_plant_net"]))
    assert set(res["by_crop"]) == set(per)
    for crop, d in per.items():
        for k, v in d.items():
            kind, side = k.split("_")
            kind = kind.replace("-", "_")
            # seeds.csv rounds to 4 decimals
            assert abs(res["by_crop"][crop][kind][f"{side}_mean_growth"] - np.mean(v)) < 2e-4, (crop, k)
