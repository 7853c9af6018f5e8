"""`nqr-train import`: a farm's camera folders become a dataset the Rust tools read, with
each capture's time the file's, as the daemons take it."""

import json
import os
import shutil
import subprocess
from datetime import datetime
from pathlib import Path

import pytest

from nqr_train.cli import main
from nqr_train.dataset import Farm
from nqr_train.farmrun import PROFILE, binary
from nqr_train.label import Labeller
from nqr_train.sim import config, farm


@pytest.fixture(scope="module")
def camera_folders(tmp_path_factory):
    """A simulated farm laid out as a farm has it: a folder per robot of the images its
    camera wrote (file times the capture times), and a calibration per robot."""
    src = tmp_path_factory.mktemp("sim")
    farm.generate(config.preset("paper", growers=3, seed=4, captures=2), src, workers=1, progress=False)
    meta = json.loads((src / "farm.json").read_text())
    cams = tmp_path_factory.mktemp("cams")
    role = {r["name"]: r["role"] for r in meta["robots"]}
    for c in meta["captures"]:
        side = "seeding" if role[c["robot"]] == "seeder" else "growing"
        dst = cams / side / c["robot"] / Path(c["image"]).name
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(src / c["image"], dst)
        t = datetime.fromisoformat(c["time"].replace("Z", "+00:00")).timestamp()
        os.utime(dst, (t, t))
    shutil.copytree(src / "cameras", cams / "calibrations")
    # What a camera folder also holds and the daemons do not take: not captures either.
    robot = next(iter((cams / "growing").iterdir()))
    (robot / ".preview.jpg").write_bytes(b"x")
    (robot / "0099.jpg.part").write_bytes(b"x")
    (robot / "notes.txt").write_text("x")
    return src, cams, meta


def _import(cams: Path, out: Path, *extra: str) -> int:
    return main(["import", "--seeding", str(cams / "seeding"), "--growing", str(cams / "growing"),
                 "--cameras", str(cams / "calibrations"), "--grid", "8x12", "--bench", "2x5", "--out", str(out),
                 *extra])  # fmt: skip


def test_camera_folders_become_the_farm_the_simulator_wrote(camera_folders, tmp_path):
    src, cams, meta = camera_folders
    out = tmp_path / "farm"
    assert _import(cams, out) == 0
    got = json.loads((out / "farm.json").read_text())
    assert got["grid"] == meta["grid"] and got["bench"] == meta["bench"]
    assert sorted((r["name"], r["role"], r.get("slots")) for r in got["robots"]) == sorted(
        (r["name"], r["role"], r.get("slots")) for r in meta["robots"]
    )

    def when(c):
        return datetime.fromisoformat(c["time"].replace("Z", "+00:00")).timestamp()

    want = {(c["robot"], Path(c["image"]).name): when(c) for c in meta["captures"]}
    have = {(c["robot"], Path(c["image"]).name): when(c) for c in got["captures"]}
    assert want.keys() == have.keys()
    assert max(abs(want[k] - have[k]) for k in want) < 1e-3  # to the millisecond, as the daemons read it
    for c in got["captures"]:
        assert (out / c["image"]).read_bytes() == (src / c["image"]).read_bytes()
    # The Rust tools read it as they read the simulator's, with nothing labelled yet.
    info = subprocess.run([binary("nqr-tools", PROFILE), "dataset-info", "--data", out], capture_output=True,
                          text=True)  # fmt: skip
    assert info.returncode == 0, info.stderr
    counts = json.loads(info.stdout)
    seeding = sum(1 for c in meta["captures"] if c["image"].startswith("seeding/"))
    assert (counts["seeding_images"], counts["bench_images"]) == (seeding, len(meta["captures"]) - seeding)
    assert (counts["labelled_seeding_images"], counts["labelled_bench_images"]) == (0, 0)
    # And the labelling page opens it, every capture in its robot's order.
    lab = Labeller(Farm.open(out), 0.375)
    assert len(lab.images) == len(meta["captures"]) and lab.labelled() == {}


def test_what_cannot_make_a_farm_is_named(camera_folders, tmp_path, capsys):
    _, cams, _ = camera_folders
    bad = tmp_path / "cams"
    shutil.copytree(cams, bad, symlinks=True)
    (bad / "calibrations" / "G001.json").unlink()
    assert _import(bad, tmp_path / "a") == 1
    assert "G001.json: file not found" in capsys.readouterr().err
    shutil.copy(cams / "calibrations" / "G001.json", bad / "calibrations")
    cal = json.loads((bad / "calibrations" / "G002.json").read_text())
    (bad / "calibrations" / "G002.json").write_text(json.dumps({**cal, "width": cal["width"] + 2}))
    assert _import(bad, tmp_path / "b") == 1
    assert "G002.json: calibrated for" in capsys.readouterr().err
    shutil.copy(cams / "calibrations" / "G002.json", bad / "calibrations")
    (bad / "growing" / "G 9").mkdir()
    assert _import(bad, tmp_path / "c") == 1
    assert "'G 9' is not a robot name" in capsys.readouterr().err
    (bad / "growing" / "G 9").rmdir()
    (bad / "growing" / "G009").mkdir()
    assert _import(bad, tmp_path / "d") == 1
    assert "G009: no .jpg, .jpeg or .png image" in capsys.readouterr().err
    (bad / "growing" / "G009").rmdir()
    assert _import(bad, tmp_path / "e") == 0
    assert _import(bad, tmp_path / "e") == 1
    assert "already exists" in capsys.readouterr().err
    assert not any(p.name.endswith(".importing") for p in tmp_path.iterdir()), "no half-written dataset is left"
