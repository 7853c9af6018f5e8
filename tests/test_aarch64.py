"""The aarch64 build, run under qemu-aarch64: its grower pipeline gives the x86 build's
rafts and codes on simulated bench images, and an aarch64 grower and an x86 seeder match a
small farm over loopback.

Needs the cross-build (scripts/cross-aarch64). Without it these tests are skipped, unless
NQR_AARCH64=require (scripts/test sets it after building), when a missing build fails."""

import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from test_farm_over_zenoh import _free_port

from nqr_train.dataset import Farm
from nqr_train.farmrun import PROFILE, ROOT, FarmRun, binary
from nqr_train.sim import config, farm

A64 = ROOT / "target" / "aarch64-unknown-linux-gnu" / "release"
QEMU = ROOT / "scripts" / "run-aarch64"


@pytest.fixture(scope="module")
def a64_grower() -> Path:
    exe = A64 / "nqr-grower"
    if not exe.is_file() or not (ROOT / ".nqr-cross-env").is_file():
        if os.environ.get("NQR_AARCH64") == "require":
            pytest.fail(f"{exe} missing: scripts/cross-aarch64 did not build it")
        pytest.skip("no aarch64 build (scripts/cross-aarch64)")
    if shutil.which("qemu-aarch64") is None:
        pytest.fail("qemu-aarch64 missing (Debian package qemu-user; scripts/cross-aarch64 installs it)")
    return exe


@pytest.fixture(scope="module")
def small_farm(tmp_path_factory) -> Farm:
    d = tmp_path_factory.mktemp("farm") / "paper-g2"
    farm.generate(config.preset("paper", growers=2, seed=91, captures=1, slot_fill=0.8), d, workers=1, progress=False)
    return Farm.open(d)


def _busiest(f: Farm) -> str:
    """The grower with the most rafts on its bench: one emulated grower costs ~100 s per capture."""
    pairs = f.correspondence()["pairs"]
    return max(sorted({p["grower"] for p in pairs}), key=lambda g: sum(p["grower"] == g for p in pairs))


def _encode(cmd: list, cfg: Path, images: list[Path]) -> dict:
    out = subprocess.run(
        [*map(str, cmd), "encode", "--config", str(cfg), "--threads", "2", "--passes", "2", *map(str, images)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout)


def test_aarch64_grower_gives_the_x86_codes(a64_grower, small_farm, tmp_path):
    robots = FarmRun(small_farm, tmp_path / "robots", 9, growers=[_busiest(small_farm)])
    robots.layout()  # only for the grower's config
    robot = robots.growers[0]
    images = [small_farm.root / c["image"] for c in small_farm.meta["captures"] if c["robot"] == robot]
    cfg = robots.robot_dir(robot) / "grower.toml"
    x86 = _encode([binary("nqr-grower", PROFILE)], cfg, images)
    arm = _encode([QEMU, a64_grower], cfg, images)
    assert x86["arch"] == "x86_64" and arm["arch"] == "aarch64"
    assert x86["model"] == arm["model"]
    pairs = zip(x86["images"], arm["images"], strict=True)
    worst_code, worst_px, rafts = 0.0, 0.0, 0
    for a, b in pairs:
        assert [r["slot"] for r in a["rafts"]] == [r["slot"] for r in b["rafts"]], a["image"]
        assert [r["accepted"] for r in a["rafts"]] == [r["accepted"] for r in b["rafts"]], a["image"]
        for ra, rb in zip(a["rafts"], b["rafts"], strict=True):
            worst_px = max(worst_px, float(np.abs(np.array(ra["corners"]) - np.array(rb["corners"])).max()))
            if not ra["accepted"]:
                continue
            rafts += 1
            for key in ("codes16", "codes128"):
                ca, cb = np.array(ra[key]), np.array(rb[key])
                assert ca.shape == cb.shape and ca.shape[0] == 2, key
                worst_code = max(worst_code, float(np.abs(ca - cb).max()))
    assert rafts >= 5, rafts
    # ONNX Runtime's arm64 kernels sum in another order than its x86 ones. Codes are unit
    # vectors sent in steps of 1/127: stay within half a step.
    assert worst_code < 0.5 / 127, worst_code
    assert worst_px < 0.05, worst_px
    print(
        f"aarch64 vs x86: {rafts} rafts, max code difference {worst_code:.2e}, max corner difference {worst_px:.2e} px"
    )


def test_aarch64_grower_matches_with_an_x86_seeder(a64_grower, small_farm, tmp_path):
    run = FarmRun(
        small_farm,
        tmp_path / "robots",
        _free_port(),
        profile=PROFILE,
        settle_s=2.0,
        growers=[_busiest(small_farm)],
        growth=False,
        grower_command=[str(QEMU), str(a64_grower)],
    )
    run.layout()
    expected = run.expected_queries()
    assert expected >= 5
    run.start()
    try:
        time.sleep(2.0)
        run.feed_seeding()
        deadline = time.time() + 120
        while run.status().get("queries", 0) < expected and time.time() < deadline:
            time.sleep(0.5)
        run.feed_growing(0)
        # The emulated grower is slow, and slower still on a loaded 2-core machine: one of
        # six decisions was still missing at 300 s once (CI of f2eb5b1).
        deadline = time.time() + 600
        while run.status().get("decisions", 0) < expected and time.time() < deadline:
            for name, p in run.procs.items():
                assert p.poll() is None, f"{name} exited: see {run.work / 'logs' / (name + '.log')}"
            time.sleep(1.0)
        res = run.score()
        assert res["decisions"] == expected and res["top1"] >= 80, (res, run.status())
        print(f"aarch64 grower, x86 seeder: {res}")
    finally:
        codes = run.stop_all()
    assert all(c == 0 for c in codes.values()), codes
