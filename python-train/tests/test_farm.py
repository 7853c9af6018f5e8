"""The farm's bookkeeping: a bijection on matched rafts, an open set, a time series,
the planted effect, and the same bytes for the same seed."""

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np

from nqr_train.dataset import Farm
from nqr_train.sim import config, farm


def test_correspondence_is_a_bijection_on_matched_rafts(small_farm):
    f = Farm.open(small_farm)
    corr = f.correspondence()
    seeds = {lab["raft"] for lab in f.seeding_labels()}
    grows = {f"{lab['robot']}/{r['slot']}" for lab in f.growing_labels() for r in lab["rafts"]}
    pairs = corr["pairs"]
    s_ids = [p["seeding"] for p in pairs]
    g_ids = [f"{p['grower']}/{p['slot']}" for p in pairs]
    assert len(set(s_ids)) == len(s_ids) and len(set(g_ids)) == len(g_ids)
    assert set(s_ids) <= seeds and set(g_ids) <= grows
    # Open set: every grow raft is matched or listed as having no seeding image, and
    # every seeding raft is matched or listed as never placed.
    assert set(g_ids) | set(corr["grow_rafts_without_seeding_image"]) == grows
    assert set(s_ids) | set(corr["seeding_rafts_never_placed"]) == seeds
    assert not set(s_ids) & set(corr["seeding_rafts_never_placed"])


def test_paper_farm_has_an_open_set_and_turned_rafts():
    cfg = config.preset("paper", growers=100, seed=0)
    p = farm.plan(cfg)
    placed = [r for b in p.benches for r in b]
    # Like the paper's 100-robot set: about 473 grow rafts, and at least 100 queries.
    assert 400 < len(placed) < 550
    assert sum(r.has_seeding_image for r in placed) >= 100
    assert any(not r.has_seeding_image for r in placed)
    assert len(p.shots) > sum(r.has_seeding_image for r in placed)  # some never reach a bench
    turned = np.mean([r.rotated_180 for r in placed])
    assert 0.4 < turned < 0.6


def test_bench_is_photographed_as_a_time_series_from_day_ten(small_farm, small_cfg):
    f = Farm.open(small_farm)
    labels = f.growing_labels()
    by_robot = {}
    for lab in labels:
        by_robot.setdefault(lab["robot"], []).append(lab)
    p = farm.plan(small_cfg)
    for labs in by_robot.values():
        assert [lab["capture"] for lab in labs] == list(range(small_cfg.captures))
        times = [lab["time"] for lab in labs]
        assert times == sorted(times)
    for g, bench in enumerate(p.benches):
        first = p.capture_days[g][0]
        ages = [first - p.seeded_day[r.raft] for r in bench]
        assert min(ages) >= small_cfg.first_capture_day - 1e-9


def test_seed_labels_match_the_truth(small_farm):
    f = Farm.open(small_farm)
    truth = np.load(small_farm / "truth" / "seeds.npz")
    ids = list(truth["seeding_raft"])
    for lab in f.seeding_labels()[:5]:
        k = ids.index(lab["raft"])
        mine = truth["raft"] == k
        uv = np.stack([truth["u"][mine], truth["v"][mine]], axis=1)
        got = np.array(lab["seeds"])[:, 2:]
        assert np.allclose(np.round(uv, 4), got)
        # Seeds lie inside the grid, on the soil.
        assert (got[:, 0] > 0).all() and (got[:, 0] < f.cols).all()


def test_planted_effect_is_in_the_truth():
    cfg = config.preset("paper", growers=10, seed=3)
    p = farm.plan(cfg)
    from nqr_train.sim import raft as rafts
    from nqr_train.sim.config import PLANT_TYPES

    d, germ, rate = [], [], []
    for r in range(len(p.plant_of)):
        ident = rafts.make_raft(cfg, r, PLANT_TYPES[p.plant_of[r]])
        d.append(ident.hole_distance)
        germ.append(ident.germinated)
        rate.append(ident.rate)
    d, germ, rate = map(np.concatenate, (d, germ, rate))
    centre, edge = d < 0.1, d > 0.3
    assert germ[centre].mean() > germ[edge].mean() + 0.2
    assert rate[centre & germ].mean() > rate[edge & germ].mean() * 1.2
    # About a quarter to a half of seeds straying far from the hole (the paper: 46.8% at the edge).
    assert 0.25 < edge.mean() < 0.6


def test_grow_coverage_grows_over_the_time_series(small_farm):
    g = np.load(small_farm / "truth" / "growth.npz")
    cov = g["coverage"].astype(np.float32)  # rafts x captures x rows x cols x 5 x 5
    per_capture = cov.mean(axis=(0, 2, 3, 4, 5))
    assert per_capture[-1] > per_capture[0] > 0


def _digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.name != "summary.json":  # summary holds the wall time
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_same_seed_gives_the_same_bytes_whatever_the_worker_count(tmp_path):
    cfg = config.preset("paper", growers=2, seed=9, captures=1)
    farm.generate(cfg, tmp_path / "a", workers=1, progress=False)
    farm.generate(cfg, tmp_path / "b", workers=2, progress=False)
    farm.generate(cfg.replace(seed=10), tmp_path / "c", workers=2, progress=False)
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")
    assert _digest(tmp_path / "a") != _digest(tmp_path / "c")


def test_robots_see_no_truth(small_farm):
    # farm.json (what a robot reads) names images, robots, cameras and times only.
    meta = json.loads((small_farm / "farm.json").read_text())
    text = json.dumps(meta)
    for word in ("seeding_raft", 'slot": ', "rotated_180", "germinat"):
        assert word not in text
    # Capture file names do not reveal which raft is which.
    names = [c["image"] for c in meta["captures"]]
    assert all(n.startswith(("seeding/", "growing/")) for n in names)


def test_worker_pool_does_not_hang_after_the_parent_used_opencv_threads(tmp_path):
    # Regression: cv2.setNumThreads(1) inside a forked child deadlocked once the parent
    # had run a multi-threaded OpenCV call. Run in a subprocess so a hang fails the test.
    import subprocess
    import sys

    code = (
        "import cv2, numpy as np, pathlib; from nqr_train.sim import config, farm;"
        "cv2.GaussianBlur(np.zeros((2000, 2000), np.float32), (0, 0), 3);"
        "cfg = config.preset('easy', growers=1, seed=1, captures=1);"
        f"print(farm.generate(cfg, pathlib.Path({str(tmp_path)!r}), workers=2, progress=False)['bench_images'])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "1"


def test_a_farm_renders_the_same_after_another_farm_in_the_same_process():
    """Robot numbers repeat across farms: a cached camera of another farm must not draw
    this farm's images (they would disagree with their labels)."""
    a = config.preset("easy", growers=1, captures=1, seed=3)
    b = config.preset("easy", growers=1, captures=1, seed=5)
    shot = farm.plan(b).shots[0]
    farm._COMPOSERS.clear()
    fresh = farm.render_seeding(b, farm.plan(b), shot, None)["bgr"]
    farm._COMPOSERS.clear()
    farm.render_seeding(a, farm.plan(a), farm.plan(a).shots[0], None)
    after = farm.render_seeding(b, farm.plan(b), shot, None)["bgr"]
    assert np.array_equal(fresh, after)


def test_fisheye_growers_are_seen_through_their_own_lens_model(tmp_path):
    from nqr_train import align

    cfg = config.preset("paper", growers=4, seed=41, captures=1, grow_fisheye=0.5)
    fish = [farm.grower_camera(cfg, g).fisheye for g in range(4)]
    assert any(fish) and not all(fish), fish  # half of them, on a stream of their own:
    plain = config.preset("paper", growers=4, seed=41, captures=1)
    for g in range(4):  # the pinhole growers are the cameras the farm had without fisheyes
        a, b = farm.grower_camera(cfg, g), farm.grower_camera(plain, g)
        assert fish[g] or (np.array_equal(a.K, b.K) and np.array_equal(a.dist, b.dist)), g
    farm.generate(cfg, tmp_path / "f", workers=1, progress=False)
    f = Farm.open(tmp_path / "f")
    grid = np.array([[j, i] for i in range(f.rows + 1) for j in range(f.cols + 1)], np.float64)

    def residual(lens, vertices) -> float:
        u = lens.undistort_points(np.array(vertices))
        H, _ = cv2.findHomography(grid, u, 0)
        return float(np.abs(cv2.perspectiveTransform(grid[None], H)[0] - u).max())

    seen = {True: [], False: []}
    for lab in f.growing_labels():
        cal = f.camera(lab["robot"])
        assert cal["model"] == ("opencv-fisheye" if fish[int(lab["robot"][1:])] else "opencv-pinhole")
        lens = align.Lens.from_calibration(cal)
        as_pinhole = align.Lens.from_calibration({**cal, "model": "opencv-pinhole"})
        for r in lab["rafts"]:
            seen[lens.fisheye].append((residual(lens, r["vertices"]), residual(as_pinhole, r["vertices"])))
    fe, pin = np.array(seen[True]), np.array(seen[False])
    # A flat raft is one homography once its own lens model is undone (labels are
    # rounded to 1e-3 px); a fisheye read as a pinhole lens is not.
    assert len(fe) and len(pin) and fe[:, 0].max() < 0.02 and pin[:, 0].max() < 0.02, (fe[:, 0].max(), pin[:, 0].max())
    assert np.median(fe[:, 1]) > 1.0, np.median(fe[:, 1])
