"""End to end: when the committed models do not fit a farm's images (every image replaced by
smooth noise), `nqr-tools eval` and `nqr-seeder growth` exit 1 naming the farm after writing
their figures, and a running grower says so in its log and status file (docs/models.md,
"When the models do not fit a farm"); the untouched simulated farm passes the same checks."""

import json
import os
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_farm_over_zenoh import _free_port, _wait

from nqr_train.dataset import Farm
from nqr_train.farmrun import PROFILE, FarmRun, binary
from nqr_train.sim import config, farm

MODELS = Path(__file__).resolve().parents[1] / "models"
NOT_FIT = "do not fit"  # in every message of nqr_core::health that says the models do not fit


def _smooth_noise(shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """Blurred random colours of an image's shape: nothing for the networks to find."""
    h, w = shape[:2]
    coarse = rng.integers(0, 256, (h // 32 + 1, w // 32 + 1, 3), dtype=np.uint8)
    return cv2.GaussianBlur(cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC), (0, 0), 8)


def _tiny_farm(d: Path, noise: bool) -> Path:
    """The smallest farm (easy preset, one grower) with two bench captures, so a grower sees two
    images; with `noise`, every seeding and bench image is replaced by noise of the same size and
    format (as python-train/tests/test_evaluate.py's noise farm)."""
    farm.generate(config.preset("easy", growers=1, captures=2, seed=3), d, workers=1, progress=False)
    if noise:
        rng = np.random.default_rng(0)
        images = sorted(d.glob("seeding/*/*.jpg")) + sorted(d.glob("growing/*/*.jpg"))
        assert len(images) > 2
        for p in images:
            assert cv2.imwrite(str(p), _smooth_noise(cv2.imread(str(p)).shape, rng))
    return d


@pytest.fixture(scope="module")
def noise_farm(tmp_path_factory) -> Path:
    for name in ("nqr-seeder", "nqr-grower", "nqr-tools"):
        binary(name, PROFILE)  # built by scripts/test
    return _tiny_farm(tmp_path_factory.mktemp("noise") / "farm", noise=True)


@pytest.fixture(scope="module")
def simulated_farm(tmp_path_factory) -> Path:
    return _tiny_farm(tmp_path_factory.mktemp("simulated") / "farm", noise=False)


def _seeder(*args) -> subprocess.CompletedProcess:
    """The seeder's command (its growth report), or nqr-tools' for eval."""
    exe = "nqr-tools" if args[0] == "eval" else "nqr-seeder"
    cmd = [binary(exe, PROFILE), *args]
    return subprocess.run([str(a) for a in cmd], capture_output=True, text=True, timeout=300)


def test_eval_on_a_farm_the_models_do_not_fit_exits_1_after_writing_the_figures(noise_farm, tmp_path):
    out = tmp_path / "eval.json"
    r = _seeder("eval", "--data", noise_farm, "--models", MODELS, "--json", out)
    assert r.returncode == 1, (r.returncode, r.stderr[-2000:])
    assert f"farm {noise_farm}: only 0 of" in r.stderr and NOT_FIT in r.stderr, r.stderr
    res = json.loads(out.read_text())  # written before the failure
    for side in ("seeding", "growing"):
        assert res["alignment"][side]["rafts"] > 0 and res["alignment"][side]["aligned_share"] == 0.0, res["alignment"]
    # Queries there are (the labels say so), none aligned: each is a miss, a real 0 and not
    # 100 (nor null, which is for no queries at all).
    assert res["queries"] > 0 and res["aligned_queries"] == 0, (res["queries"], res["aligned_queries"])
    assert res["top1"] == 0.0, (res["top1"], res["candidates"])
    for size, t in res["table2"].items():
        for mode in ("single", "multi"):
            assert t[mode]["top1"] == 0.0, (size, mode, t[mode], res["candidates"])
    assert {t["top1"] for t in res["table4"]} == {0.0}, res["table4"]


def test_eval_min_aligned_0_turns_the_check_off(noise_farm, tmp_path):
    out = tmp_path / "eval.json"
    r = _seeder("eval", "--data", noise_farm, "--models", MODELS, "--json", out, "--min-aligned", "0")
    assert r.returncode == 0, r.stderr[-2000:]
    assert NOT_FIT not in r.stderr


def test_eval_on_the_simulated_farm_passes_the_default_minimum(simulated_farm, tmp_path):
    out = tmp_path / "eval.json"
    r = _seeder("eval", "--data", simulated_farm, "--models", MODELS, "--json", out)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(out.read_text())
    for side in ("seeding", "growing"):
        assert res["alignment"][side]["aligned_share"] >= 0.8, res["alignment"]


def test_growth_on_a_farm_the_models_do_not_fit_exits_1_after_writing_the_report(noise_farm, tmp_path):
    out = tmp_path / "growth"
    r = _seeder("growth", "--data", noise_farm, "--models", MODELS, "--out", out)
    assert r.returncode == 1, (r.returncode, r.stderr[-2000:])
    assert f"farm {noise_farm}: only 0 of" in r.stderr and NOT_FIT in r.stderr, r.stderr
    res = json.loads((out / "growth.json").read_text())
    for side in ("seeding", "growing"):
        a = res["alignment"][side]
        assert a["rafts"] > 0 and (a["aligned_share"] is None or a["aligned_share"] < 0.8), res["alignment"]


def _drop(src: Path, camera: Path) -> None:
    """Into the camera directory the way camera software does: a temporary name, then rename."""
    tmp = camera / f".{src.name}.part"
    tmp.write_bytes(src.read_bytes())
    os.replace(tmp, camera / src.name)


def _grower_after(farm_dir: Path, work: Path, captures: int = 2, timeout: float = 120):
    """A router and the farm's grower (status file, `[alignment] window = 2`) on loopback,
    fed the farm's bench images; its status once it has encoded `captures` of them, its log,
    and its exit code on SIGTERM."""
    run = FarmRun(Farm.open(farm_dir), work, _free_port(), profile=PROFILE, growth=False)
    run.layout()  # the robots' directories and configs; only the router and the grower run
    (g,) = run.growers
    status = run.robot_dir(g) / "status.json"
    cfg = run.robot_dir(g) / "grower.toml"
    # FarmRun's config has the status file; the last table it writes is [network].
    assert f"status_file = {json.dumps(str(status))}" in cfg.read_text()
    cfg.write_text(f"{cfg.read_text()}multicast_scouting = false\n[alignment]\nmin_share = 0.8\nwindow = 2\n")
    images = sorted((farm_dir / "growing" / g).glob("*.jpg"))
    assert len(images) >= captures
    camera = run.robot_dir(g) / "camera"
    assert not any(camera.iterdir())
    run.start_router()
    run.start_grower(g)
    try:

        def encoded():
            if run.procs[g].poll() is not None:
                raise AssertionError(f"{g} exited with {run.procs[g].returncode}")
            try:
                st = json.loads(status.read_text())
            except (OSError, json.JSONDecodeError):
                return None
            return st if st.get("captures", 0) >= captures else None

        # The grower writes its status once its session is open; a capture before is kept.
        for p in images[:captures]:
            _drop(p, camera)
        st = _wait(encoded, timeout, f"{g} to encode {captures} captures")
    finally:
        codes = run.stop_all()
    log = (work / "logs" / f"{g}.log").read_text(errors="replace")
    assert "panicked" not in log, log[-3000:]
    return st, log, codes[g]


def test_a_grower_fed_noise_says_the_models_do_not_fit(noise_farm, tmp_path):
    st, log, code = _grower_after(noise_farm, tmp_path / "robots")
    a = st["alignment"]
    assert set(a) == {"captures", "found", "fitted", "fitted_share", "mean_score", "last", "problem"}, a
    assert isinstance(a["problem"], str) and NOT_FIT in a["problem"], st
    assert a["captures"] == 2 and (a["fitted_share"] is None or a["fitted_share"] < 0.8), a
    errors = [line for line in log.splitlines() if " ERROR " in line and NOT_FIT in line]
    assert errors, log[-3000:]
    assert st["rafts_announced"] == 0, st
    assert code == 0, (code, log[-3000:])  # SIGTERM: a clean stop


def test_a_grower_fed_the_simulated_farm_raises_no_alarm(simulated_farm, tmp_path):
    st, log, code = _grower_after(simulated_farm, tmp_path / "robots")
    a = st["alignment"]
    assert a["problem"] is None and a["captures"] == 2 and a["fitted_share"] >= 0.8, a
    assert st["rafts_announced"] > 0, st
    assert not [line for line in log.splitlines() if " ERROR " in line], log[-3000:]
    assert code == 0, (code, log[-3000:])
