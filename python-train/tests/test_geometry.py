"""Labels agree with the pixels: projected vertices land on the rendered grid, the
published calibration undistorts exactly, and cameras differ as the paper says."""

import cv2
import numpy as np
import pytest

from nqr_train.sim import config, farm
from nqr_train.sim.camera import make_camera


def _gray_at(img: np.ndarray, pts: np.ndarray) -> np.ndarray:
    g = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32)
    x = np.clip(np.round(pts[:, 0]).astype(int), 0, g.shape[1] - 1)
    y = np.clip(np.round(pts[:, 1]).astype(int), 0, g.shape[0] - 1)
    return g[y, x]


def _clean(cfg):
    # No seeds, specks or sensor noise: only foam walls and soil remain to be told apart.
    return cfg.replace(specks_per_cell=0.0, noise_sigma=0.0, empty_cell_rate=1.0)


def test_seeding_vertices_land_on_the_rendered_grid_lines():
    cfg = _clean(config.preset("paper", growers=1, seed=11))
    p = farm.plan(cfg)
    res = farm.render_seeding(cfg, p, p.shots[0], out=None)
    img, lab = res["bgr"], res["label"]
    v = np.array(lab["vertices"])
    on_grid = _gray_at(img, v)
    # Cell centres (mean of each cell's four vertices) are the dark hole.
    vv = v.reshape(cfg.rows + 1, cfg.cols + 1, 2)
    centres = ((vv[:-1, :-1] + vv[1:, 1:] + vv[:-1, 1:] + vv[1:, :-1]) / 4).reshape(-1, 2)
    in_cell = _gray_at(img, centres)
    threshold = (np.median(on_grid) + np.median(in_cell)) / 2
    assert np.mean(on_grid > threshold) > 0.98
    assert np.mean(in_cell < threshold) > 0.98
    # A label a quarter cell off (diagonally) would sit on soil.
    off = v + (vv[1, 1] - vv[0, 0]) / 4
    assert np.mean(_gray_at(img, off) > threshold) < 0.3


def test_grow_vertices_land_on_the_grid_of_every_raft_on_the_bench():
    cfg = _clean(config.preset("paper", growers=2, seed=12, captures=1))
    p = farm.plan(cfg)
    res = farm.render_grower(cfg, p, 0, out=None)
    img = res["images"][0]
    lab = res["labels"][0]
    assert len(lab["rafts"]) == len(p.benches[0])
    for r in lab["rafts"]:
        v = np.array(r["vertices"])
        vv = v.reshape(cfg.rows + 1, cfg.cols + 1, 2)
        centres = ((vv[:-1, :-1] + vv[1:, 1:] + vv[:-1, 1:] + vv[1:, :-1]) / 4).reshape(-1, 2)
        on_grid, in_cell = _gray_at(img, v), _gray_at(img, centres)
        threshold = (np.median(on_grid) + np.median(in_cell)) / 2
        assert np.mean(on_grid > threshold) > 0.98, r["slot"]
        assert np.mean(in_cell < threshold) > 0.98, r["slot"]


def test_plane_lookup_inverts_projection():
    rng = np.random.default_rng(0)
    cam = make_camera(rng, (1280, 720), 24.0, (-0.15, -0.06), 5.0)
    X, Y = cam.plane_lookup()
    pts = np.stack([rng.uniform(-20, 20, 50), rng.uniform(-12, 12, 50)], axis=1)
    pix = cam.project(pts)
    inside = (pix[:, 0] > 0) & (pix[:, 0] < 1279) & (pix[:, 1] > 0) & (pix[:, 1] < 719)
    u, v = np.round(pix[inside]).astype(int).T
    back = np.stack([X[v, u], Y[v, u]], axis=1)
    # Within half a pixel of rounding: 1/24 cell per pixel.
    assert np.abs(back - pts[inside]).max() < 0.04


def test_published_calibration_straightens_the_grid_rows(small_farm):
    from nqr_train.dataset import Farm

    f = Farm.open(small_farm)
    lab = f.growing_labels()[0]
    cal = f.camera(lab["robot"])
    K, dist = np.array(cal["K"]), np.array(cal["dist"])
    v = np.array(lab["rafts"][0]["vertices"]).reshape(f.rows + 1, f.cols + 1, 2)

    def worst_line_residual(pts):
        res = []
        for row in pts:
            c = row - row.mean(0)
            _, s, _ = np.linalg.svd(c)
            res.append(s[1] / np.sqrt(len(row)))
        return max(res)

    raw = worst_line_residual(v)
    und = cv2.undistortPoints(v.reshape(-1, 1, 2), K, dist, P=K).reshape(v.shape)
    # Distortion bends grid lines on the grower camera; undistortion makes them straight.
    assert raw > 0.3
    assert worst_line_residual(und) < 0.05


def test_seeding_camera_has_more_pixels_per_cell_than_growers(small_farm):
    from nqr_train.dataset import Farm

    f = Farm.open(small_farm)
    s = np.array(f.seeding_labels()[0]["vertices"])
    g = np.array(f.growing_labels()[0]["rafts"][0]["vertices"])
    step = lambda v: np.median(np.linalg.norm(np.diff(v.reshape(f.rows + 1, f.cols + 1, 2), axis=1), axis=2))  # noqa: E731
    assert step(s) > 2 * step(g)


@pytest.mark.parametrize("name", ["easy", "paper", "hard"])
def test_every_raft_lies_inside_its_camera_image(name):
    cfg = config.preset(name, growers=150, seed=1)
    p = farm.plan(cfg)
    outline = farm.raft_outline(cfg)
    for g in range(cfg.growers):
        cam = farm.grower_camera(cfg, g)
        for pose in farm.bench_poses(cfg, p, g):
            c = cam.project(farm._apply(pose, outline))
            assert c.min() > 2 and (c[:, 0] < cam.width - 3).all() and (c[:, 1] < cam.height - 3).all(), (g, c)
    for shot in p.shots[:50]:
        cam = farm.seeder_camera(cfg, shot.seeder)
        assert cam.width == cfg.seed_image[0]
