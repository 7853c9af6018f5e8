"""`nqr-grower layout`: the bench's slot centres measured from a capture of a full bench, through
the grower's own models and lens, put every labelled raft in its own slot, fisheye or not; a
capture that is not of a full bench is refused naming the file (docs/deploy.md). And the layouts
FarmRun gives its growers: every labelled raft nearest its own slot, on every look."""

import json
import shutil
import subprocess
import tomllib
from pathlib import Path

import numpy as np
import pytest
from test_farm_over_zenoh import _free_port

from nqr_train.dataset import Farm
from nqr_train.farmrun import PROFILE, FarmRun, bench_centres, binary
from nqr_train.sim import config, farm

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "two-robots"


def _layout(cfg: Path, *images: Path) -> subprocess.CompletedProcess:
    cmd = [binary("nqr-grower", PROFILE), "layout", "--config", cfg, *images]
    return subprocess.run([str(a) for a in cmd], capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("fisheye", [0.0, 1.0], ids=["pinhole", "fisheye"])
def test_measured_slot_centres_put_every_raft_in_its_own_slot(tmp_path, fisheye):
    # Measured on each grower's first capture, checked on its second (the plants grew).
    d = tmp_path / "farm"
    cfg = config.preset("paper", growers=2, seed=83, captures=2, slot_fill=1.0, grow_fisheye=fisheye)
    farm.generate(cfg, d, workers=1, progress=False)
    f = Farm.open(d)
    run = FarmRun(f, tmp_path / "robots", _free_port(), profile=PROFILE, growth=False)
    run.layout()
    labels = f.growing_labels()
    for g in _growers(f):
        first = next(lab for lab in labels if lab["robot"] == g and lab["capture"] == 0)
        assert len(first["rafts"]) == 10, first["image"]  # a full bench
        out = _layout(run.robot_dir(g) / "grower.toml", f.root / first["image"])
        assert out.returncode == 0, out.stderr
        layout = tomllib.loads(out.stdout)["bench_layout"]
        centres = np.array(layout["centres_px"])
        assert (layout["rows"], layout["cols"], centres.shape) == (2, 5, (10, 2)), out.stdout
        later = [r for lab in labels if lab["robot"] == g and lab["capture"] == 1 for r in lab["rafts"]]
        assert len(later) == 10
        for r in later:
            d_px = np.linalg.norm(centres - np.mean(r["vertices"], axis=0), axis=1)
            assert int(np.argmin(d_px)) == r["slot"], (g, r["slot"], centres.tolist())
            assert d_px[r["slot"]] < 3.0, (g, r["slot"], d_px[r["slot"]])


def test_a_capture_that_is_not_a_full_bench_is_refused_naming_it(tmp_path):
    run_dir = tmp_path / "g"
    run_dir.mkdir()
    (run_dir / "grower.toml").write_text(
        f'bench = "G000"\ncamera_dir = "{run_dir}"\ncalibration = "{FIXTURE / "G000.json"}"\n'
        f'models = "{Path(__file__).resolve().parents[1] / "models"}"\n'
        '[network]\nconnect = ["tcp/127.0.0.1:7447"]\n'  # never dialled: layout is offline
    )
    out = _layout(run_dir / "grower.toml", FIXTURE / "bench.jpg")  # 6 rafts on a bench of 10
    assert out.returncode != 0
    assert "bench.jpg" in out.stderr and "full bench" in out.stderr, out.stderr
    assert "[bench_layout]" not in out.stdout


def _nearest_own_slot(f: Farm, centres: dict) -> int:
    """How many labelled rafts lie nearer another slot's centre than their own."""
    wrong = 0
    for lab in f.growing_labels():
        c = np.array(centres[lab["robot"]])
        for r in lab["rafts"]:
            wrong += int(np.argmin(np.linalg.norm(c - np.mean(r["vertices"], axis=0), axis=1)) != r["slot"])
    return wrong


def _growers(f: Farm) -> list[str]:
    return [r["name"] for r in f.meta["robots"] if r["role"] == "grower"]


@pytest.mark.parametrize("preset", ["paper", "heldout"])
def test_farm_runs_give_each_grower_the_slot_centres_its_camera_sees(tmp_path, preset):
    # Styled farms draw each grower's image size, scale and bench layout: one pitch for
    # the farm put about one raft in twelve of a held-out farm in another slot.
    d = tmp_path / "farm"
    cfg = config.preset(preset, growers=4, seed=89, captures=1, slot_fill=1.0, full_bench_share=1.0)
    farm.generate(cfg, d, workers=1, progress=False)
    f = Farm.open(d)
    sim = bench_centres(f, _growers(f))
    assert _nearest_own_slot(f, sim) == 0
    # A farm the simulator did not draw: its labels say where the slots are, near where
    # the simulator put them (a raft lies up to a quarter cell off its slot's centre).
    (d / "truth" / "params.json").unlink()
    labelled = bench_centres(f, _growers(f))
    for g, c in sim.items():
        assert np.abs(np.array(c) - np.array(labelled[g])).max() < 25.0, g
    # A camera recalibrated since the simulator drew it: its labels too.
    cal = f.camera("G001")
    cal["K"][0][2] += 3.0
    (d / "cameras" / "G001.json").write_text(json.dumps(cal))
    farm.generate(cfg, tmp_path / "again", workers=1, progress=False)  # params.json back
    shutil.copy(tmp_path / "again" / "truth" / "params.json", d / "truth" / "params.json")
    mixed = bench_centres(Farm.open(d), _growers(f))
    assert mixed["G000"] == sim["G000"] and mixed["G001"] == labelled["G001"]


def test_a_farm_without_every_slot_labelled_says_which_grower_lacks_which(tmp_path):
    d = tmp_path / "farm"
    farm.generate(config.preset("easy", growers=2, seed=91, captures=1), d, workers=1, progress=False)
    (d / "truth" / "params.json").unlink()
    f = Farm.open(d)
    with pytest.raises(ValueError, match=r"grower G00[01]'s slots \[.*\] hold no labelled raft"):
        bench_centres(f, _growers(f))
