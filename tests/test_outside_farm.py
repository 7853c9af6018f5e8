"""End to end on a farm the simulator did not draw: the wild model set, never shown the outside
renderer's trays, cameras or depth, finds and fits the rafts of a small outside farm through
the robots' own pipeline (`nqr-tools eval`), and seed-plant matching ranks well above chance
(docs/results.md, "A farm from another renderer")."""

import json
import subprocess
from pathlib import Path

from nqr_train import outside
from nqr_train.farmrun import PROFILE, binary

WILD = Path(__file__).resolve().parents[1] / "models-wild"


def test_the_wild_set_aligns_an_outside_farm_zero_shot(tmp_path):
    d = tmp_path / "farm"
    outside.generate(d, seed=5002, growers=2, robots=5000, workers=1)  # farm 5000's tray and cameras
    out = tmp_path / "eval.json"
    cmd = [binary("nqr-tools", PROFILE), "eval", "--data", d, "--models", WILD, "--plant-cover", "soil-contrast",
           "--min-aligned", "0.8", "--json", out]  # fmt: skip
    run = subprocess.run([str(a) for a in cmd], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    res = json.loads(out.read_text())
    seeding, growing = res["alignment"]["seeding"], res["alignment"]["growing"]
    assert seeding["rafts"] > 15 and growing["rafts"] == 20
    # Measured on 100 benches of farm 5000: seeding 100% aligned, growing 94.5%.
    assert seeding["aligned_share"] >= 0.9 and growing["aligned_share"] >= 0.85, res["alignment"]
    # Codes know nothing of this look; seeds against plants carry over. Chance is 1 in ~20.
    sp = res["seed_plant"]
    assert sp["top"]["top1"] is not None and sp["top"]["top1"] >= 30.0, sp["top"]
