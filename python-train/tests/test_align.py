"""Alignment geometry: heatmap targets decode back, corners group into rafts, and with
perfect networks the pipeline recovers the labelled grid exactly."""

import numpy as np
import pytest

from nqr_train import align
from nqr_train.dataset import Farm, normalize_raft


def _logit(p):
    p = np.clip(p, 1e-6, 1 - 1e-6)
    return np.log(p / (1 - p))


def _oracle_output(shape, channels, sigma=1.0):
    """What a perfect keypoint net outputs for keypoints given in output pixels."""
    heat, off, _ = align.render_targets(shape, channels, sigma)
    return np.concatenate([_logit(heat), off])[None]


def test_targets_decode_to_the_same_points():
    pts = np.array([[10.3, 7.8], [30.0, 20.45], [3.6, 28.1]])
    out = _oracle_output((32, 40), [align.to_output(pts)])[0]
    got, _ = align.decode(out, 0, 1, 0.5)
    order = np.argsort(got[:, 0])
    np.testing.assert_allclose(got[order, :2], pts[np.argsort(pts[:, 0])], atol=1e-5)


def test_corners_group_into_rafts_despite_a_missing_corner_and_noise():
    rng = np.random.default_rng(0)
    rafts = []
    for row in range(2):
        for col in range(5):
            x0, y0 = 20 + 60 * col + rng.normal(0, 2), 10 + 80 * row + rng.normal(0, 2)
            rafts.append(np.array([[x0, y0], [x0 + 42, y0 + 1], [x0 + 43, y0 + 61], [x0 + 1, y0 + 60]]))
    by_type = [np.array([[*r[k], 0.9] for r in rafts]) for k in range(4)]
    by_type[2] = by_type[2][1:]  # raft 0 lost its bottom-right corner
    by_type[0] = np.concatenate([by_type[0], [[200.0, 150.0, 0.5]]])  # a spurious top-left
    groups = align.group_corners(by_type, aspect=12.75 / 8.75)
    assert len(groups) == 10
    for r in rafts:
        best = min(np.abs(g - r).max() for g, _ in groups)
        assert best < 4.0  # the completed corner is a parallelogram guess; the others exact


def test_touching_rafts_group_when_each_lost_a_shared_corner():
    # Two rafts side by side: the left one's top-right and the right one's top-left share a spot,
    # and the network found only one of them there (the left raft's TR).
    left = np.array([[0, 0], [42, 0], [42, 61], [0, 61]], float)
    right = left + [42.5, 0]
    by_type = [np.array([[*r[k], 0.9] for r in (left, right)]) for k in range(4)]
    by_type[0] = by_type[0][:1]  # the right raft lost its top-left corner
    groups = align.group_corners(by_type, aspect=12.75 / 8.75)
    assert len(groups) == 2
    for r in (left, right):
        assert min(np.abs(g - r).max() for g, _ in groups) < 1.0


def test_faint_corners_inside_a_raft_neither_block_nor_replace_its_sure_corners():
    # Dark cell walls: their junctions inside the raft look like the rim's corners, fainter.
    raft = np.array([[0, 0], [120, 0], [120, 80], [0, 80]], float)
    by_type = [np.array([[*raft[k], 0.8]]) for k in range(4)]
    by_type[1] = np.concatenate([by_type[1], [[50.0, 3.0, 0.3]]])  # wall junctions halfway along
    by_type[2] = np.concatenate([by_type[2], [[50.0, 78.0, 0.35]]])
    groups = align.group_corners(by_type, aspect=12.75 / 8.75)
    assert np.abs(groups[0][0] - raft).max() < 1e-9
    faint = [np.array([[*raft[k], 0.3]]) for k in range(4)]  # a raft seen faintly still groups
    assert np.abs(align.group_corners(faint, aspect=12.75 / 8.75)[0][0] - raft).max() < 1e-9


def _dark_walled_raft():
    """A black-walled seeding raft as the box network saw it (heldout farm 3102, S00): the rim's
    corners and, inside, wall junctions of every type, some surer than a rim corner."""
    rim = np.array([[71.2, 44.2], [356.7, 56.9], [346.9, 261.8], [57.7, 240.3]])
    peaks = [np.array([[71.2, 44.2, 0.77], [324.1, 111.8, 0.73], [302.0, 88.3, 0.66], [228.1, 175.8, 0.64],
                       [140.0, 147.7, 0.52]]),
             np.array([[356.7, 56.9, 0.85], [203.0, 152.1, 0.59], [299.1, 64.7, 0.58]]),
             np.array([[346.9, 261.8, 0.46], [226.5, 149.0, 0.21]]),
             np.array([[57.7, 240.3, 0.74], [246.7, 243.8, 0.19]])]  # fmt: skip
    return rim, peaks


def test_a_lone_raft_is_its_rim_not_the_junctions_of_its_walls():
    rim, peaks = _dark_walled_raft()
    aspect = 12.75 / 8.75
    assert np.abs(align.group_rafts(peaks, aspect)[0][0] - rim).max() > 20  # a junction as its top-right
    q, score = align.largest_raft(peaks, aspect)
    assert np.abs(q - rim).max() < 1e-9
    assert abs(score - np.mean([0.77, 0.85, 0.46, 0.74])) < 1e-12


def test_a_lone_raft_needs_a_peak_of_every_type_and_the_raft_shape():
    _, peaks = _dark_walled_raft()
    aspect = 12.75 / 8.75
    assert align.largest_raft([*peaks[:3], np.zeros((0, 3))], aspect) is None
    rims = [p[:1] for p in peaks]
    assert align.largest_raft(rims, 1.0, 1.05) is None  # not a square raft: the grouping decides
    assert align.largest_raft(rims, aspect) is not None


def test_touching_rafts_with_faint_shared_corners_do_not_merge():
    # Two rows of rafts touching along their long sides: the shared corners are faint, the outer
    # ones sure. Sure corners alone would make one raft of two stacked ones.
    rafts = [np.array([[x, y], [x + 60, y], [x + 60, y + 42], [x, y + 42]], float)
             for y in (10.0, 52.0) for x in (10.0 + 70 * k for k in range(5))]  # fmt: skip
    by_type = [np.array([[*r[k], 0.3 if (i < 5) == (k >= 2) else 0.8] for i, r in enumerate(rafts)])
               for k in range(4)]  # fmt: skip
    groups = align.group_rafts(by_type, aspect=12.75 / 8.75)
    assert len(groups) == 10
    for r in rafts:
        assert min(np.abs(g - r).max() for g, _ in groups) < 1e-9
    merged = align.group_corners(by_type, aspect=12.75 / 8.75)  # sure corners first, no size prior
    assert any(np.abs(g[3] - rafts[5][3]).max() < 1e-9 and np.abs(g[0] - rafts[0][0]).max() < 1e-9 for g, _ in merged)


def _box_output(corners):
    """A box output [6 x 120 x 160] with a peak of `score` at each (type, x, y, score)."""
    out = np.full((6, 120, 160), -8.0, np.float32)
    for k, x, y, score in corners:
        u, v = (x - 0.5) / align.STRIDE, (y - 0.5) / align.STRIDE
        j, i = int(np.floor(u)), int(np.floor(v))
        out[k, i, j] = np.log(score / (1 - score))
        out[4, i, j], out[5, i, j] = u - j, v - i
    return out


def test_a_bench_hole_is_guessed_onto_its_faint_corners():
    # Hand-placed rafts: the lattice is not exact (the same bench as the Rust test).
    rafts = []
    for n in range(10):
        row, col = divmod(n, 5)
        x0, y0 = 20 + 60 * col + n % 3, 10 + 80 * row + (n % 2) * 1.5
        rafts.append(np.array([[x0, y0], [x0 + 42, y0 + 1], [x0 + 43, y0 + 61], [x0 + 1, y0 + 60]]))
    faint = 7
    peaks = [(k, *r[k], 0.12 if n == faint else 0.9) for n, r in enumerate(rafts) for k in range(4)]
    peaks.append((0, rafts[faint][0][0] + 6, rafts[faint][0][1] + 5, 0.08))  # a wall junction, fainter
    found = [(r, 0.9) for n, r in enumerate(rafts) if n != faint]

    def guesses(peaks, rafts, most=10):  # through the box output, as detect_rafts decodes it
        out = _box_output(peaks)
        faint = [align.decode(out, c, 4, align.GUESS_THRESHOLD)[0] for c in range(4)]
        return align.bench_guesses(faint, (320.0, 240.0), rafts, most)

    got = guesses(peaks, found)
    assert len(got) == 1 and np.abs(got[0] - rafts[faint]).max() < 0.1
    assert guesses([p for p in peaks if p[3] > 0.5], found) == []  # an empty slot
    inner = [f for f in found if f[0][0][0] > 25]  # a missing end column could lie on either side
    assert len(inner) == 7 and len(guesses(peaks, inner)) == 1
    assert guesses(peaks, found, 9) == []  # a full bench


def test_raft_order_keeps_handedness():
    landscape = np.array([[0, 0], [120, 0], [120, 80], [0, 80]], float)
    portrait = np.array([[0, 0], [80, 0], [80, 120], [0, 120]], float)
    np.testing.assert_array_equal(align.raft_order(landscape)[0], [0, 0])
    # Portrait: the raft's u axis runs down the image from the top-right corner.
    np.testing.assert_array_equal(align.raft_order(portrait)[:2], [[80, 0], [80, 120]])


@pytest.fixture(scope="module")
def farm(small_farm):
    return Farm.open(small_farm)


def test_lens_round_trip(farm):
    lab = farm.growing_labels()[0]
    lens = align.Lens.from_calibration(farm.camera(lab["robot"]))
    raw = np.array(lab["rafts"][0]["vertices"], float)
    np.testing.assert_allclose(lens.distort_points(lens.undistort_points(raw)), raw, atol=1e-3)


def test_warp_maps_are_the_lens_of_the_homography(farm):
    lens = align.Lens.from_calibration(farm.camera(farm.growing_labels()[0]["robot"]))
    H = np.array([[2.1, 0.3, 150.0], [-0.2, 1.9, 80.0], [1e-4, -2e-4, 1.0]])
    mx, my = align.raw_maps(lens, H, (320, 200))
    xy = np.array([[0, 0], [319, 0], [0, 199], [319, 199], [160, 100], [17, 133]], float)
    q = H @ np.c_[xy, np.ones(len(xy))].T
    want = lens.distort_points((q[:2] / q[2]).T)
    got = np.stack([mx[xy[:, 1].astype(int), xy[:, 0].astype(int)], my[xy[:, 1].astype(int), xy[:, 0].astype(int)]], 1)
    np.testing.assert_allclose(got, want, atol=1e-3)


def test_ground_truth_normalization_agrees_with_per_cell_warping(farm):
    lab = farm.growing_labels()[0]
    lens = align.Lens.from_calibration(farm.camera(lab["robot"]))
    img = farm.image(lab["image"])
    v = np.array(lab["rafts"][0]["vertices"])
    H = align.raft_from_label_vertices(lens, v, farm.rows, farm.cols)
    one = align.normalize(img, lens, H, farm.rows, farm.cols, 32).astype(float)
    cells = normalize_raft(img, v, farm.rows, farm.cols, 32).astype(float)
    # Same content; the per-cell version follows the lens only piecewise.
    assert np.abs(one - cells).mean() < 6.0


def test_perfect_networks_recover_the_labelled_grid(farm):
    rows, cols, border = farm.rows, farm.cols, 0.375
    lab = next(g for g in farm.growing_labels() if len(g["rafts"]) >= 2)
    lens = align.Lens.from_calibration(farm.camera(lab["robot"]))
    img = farm.image(lab["image"])
    conf = align.AlignConf()
    geo = align.CropGeometry(rows, cols, 12)

    def box_net(x):
        _, A = align.box_input(img, conf.box_scale)
        pts = [align.image_order(lens.undistort_points(r["corners"])) for r in lab["rafts"]]
        chans = [align.to_output(align.apply_h(np.linalg.inv(A), np.array([p[k] for p in pts]))) for k in range(4)]
        return _oracle_output((x.shape[1] // 2, x.shape[2] // 2), chans)

    found, _ = align.detect_rafts(img, lens, box_net, conf, (cols + 2 * border) / (rows + 2 * border))
    assert len(found) == len(lab["rafts"])
    for r in lab["rafts"]:
        corners = align.image_order(lens.undistort_points(r["corners"]))
        c = min(found, key=lambda f: np.abs(f[0] - corners).max())[0]
        H_true = align.raft_from_label_vertices(lens, np.array(r["vertices"]), rows, cols)

        def vertex_net(x, c=c, H_true=H_true):
            _, H_box = align.crop_for(img, lens, align.raft_order(c), geo, border)
            pts = align.apply_h(
                np.linalg.inv(H_box @ geo.crop_to_raft()), align.apply_h(H_true, align.grid_points(rows, cols))
            )
            return _oracle_output((x.shape[1] // 2, x.shape[2] // 2), [align.to_output(pts)])

        fit = align.fit_raft(img, lens, c, vertex_net, geo, border, conf)
        assert fit.ok, fit.reason
        lv = np.array(r["vertices"])
        err = min(np.abs(fit.vertices - lv).max(), np.abs(fit.vertices[::-1] - lv).max())
        assert err < 0.05


def _first_grow_raft(farm):
    """The farm's first labelled grow raft: (rows, cols, border, label, lens, image, 12 px-a-cell
    crop geometry, true raft-to-image homography)."""
    rows, cols, border = farm.rows, farm.cols, 0.375
    lab = next(g for g in farm.growing_labels() if g["rafts"])
    r = lab["rafts"][0]
    lens = align.Lens.from_calibration(farm.camera(lab["robot"]))
    H_true = align.raft_from_label_vertices(lens, np.array(r["vertices"]), rows, cols)
    return rows, cols, border, r, lens, farm.image(lab["image"]), align.CropGeometry(rows, cols, 12), H_true


def _vertex_error(fit, r) -> float:
    """Mean distance of the fitted vertices from the labelled ones, in cells, either reading."""
    lv = np.array(r["vertices"])
    err = min(np.linalg.norm(fit.vertices - lv, axis=1).mean(), np.linalg.norm(fit.vertices[::-1] - lv, axis=1).mean())
    return err / np.linalg.norm(lv[1] - lv[0])


def test_a_grid_fits_when_the_box_found_its_edge_for_the_rim_but_not_a_cell_off(farm, monkeypatch):
    """Dark rims on dark trays: the box network's corners can be the grid's edge, 0.53 cells in
    from the rim's. The vertices still fit the grid; corners a whole cell out from the rim do not
    pass (the fit and the box disagree on where the raft is)."""
    rows, cols, border, r, lens, img, geo, H_true = _first_grow_raft(farm)
    edge = align.image_order(align.apply_h(H_true, align.outline(rows, cols, 0.0)))

    def net(corners):
        def vertex_net(x):
            _, H_box = align.crop_for(img, lens, align.raft_order(corners), geo, border)
            pts = align.apply_h(np.linalg.inv(H_box @ geo.crop_to_raft()),
                                align.apply_h(H_true, align.grid_points(rows, cols)))  # fmt: skip
            return _oracle_output((x.shape[1] // 2, x.shape[2] // 2), [align.to_output(pts)])

        return vertex_net

    conf = align.AlignConf()
    fit = align.fit_raft(img, lens, edge, net(edge), geo, border, conf)
    assert fit.ok, fit.reason
    assert _vertex_error(fit, r) < 0.05
    out = align.image_order(align.apply_h(H_true, align.outline(rows, cols, border + 1.0)))
    off = align.fit_raft(img, lens, out, net(out), geo, border, conf)
    assert not off.ok and "cells away" in off.reason, off.reason
    # Before the edge counted, the first raft was refused too.
    monkeypatch.setattr(align, "outline", lambda rows, cols, b, f=align.outline: f(rows, cols, border))
    assert not align.fit_raft(img, lens, edge, net(edge), geo, border, conf).ok


def test_vertex_peaks_within_one_output_pixel_fit_the_grid(farm, monkeypatch):
    """On another farm's look the vertex net's sub-pixel offsets are off by up to its output
    pixel (2 crop pixels, 1/6 of a cell at 12 px a cell): the grid still fits, and well."""
    rows, cols, border, r, lens, img, geo, H_true = _first_grow_raft(farm)
    corners = align.image_order(lens.undistort_points(r["corners"]))
    jitter = np.random.default_rng(0).uniform(-0.12, 0.12, ((rows + 1) * (cols + 1), 2))  # cells

    def vertex_net(x):
        _, H_box = align.crop_for(img, lens, align.raft_order(corners), geo, border)
        uv = align.grid_points(rows, cols) + jitter
        pts = align.apply_h(np.linalg.inv(H_box @ geo.crop_to_raft()), align.apply_h(H_true, uv))
        return _oracle_output((x.shape[1] // 2, x.shape[2] // 2), [align.to_output(pts)])

    conf = align.AlignConf()
    assert align.ransac_cells(conf, geo) == pytest.approx(2 / 12)
    assert align.ransac_cells(conf, align.CropGeometry(rows, cols, 32)) == conf.ransac_px
    fit = align.fit_raft(img, lens, corners, vertex_net, geo, border, conf)
    assert fit.ok, fit.reason
    assert _vertex_error(fit, r) < 0.05
    # Held to half an output pixel, most of these peaks would not agree on one grid.
    monkeypatch.setattr(align, "ransac_cells", lambda conf, geo: conf.ransac_px)
    strict = align.fit_raft(img, lens, corners, vertex_net, geo, border, conf)
    assert not strict.ok and "agree" in strict.reason


def test_a_guessed_raft_stands_only_on_a_well_fitted_grid(monkeypatch):
    """A guess's corners are partly inferred: its grid needs GUESS_INLIERS, a detection min_inliers."""
    detected, guess = np.zeros((4, 2)), np.ones((4, 2))
    monkeypatch.setattr(align, "detect_rafts", lambda *a, **k: ([(detected, 0.9)], [guess]))

    def fit(score):
        def fit_raft(img, lens, corners, *a):
            return align.RaftFit(corners, np.eye(3), np.zeros((117, 2)), int(117 * score), 117, score)

        return fit_raft

    geo = align.CropGeometry(8, 12, 12)
    for score, kept in [(align.GUESS_INLIERS - 0.01, 1), (align.GUESS_INLIERS, 2)]:
        monkeypatch.setattr(align, "fit_raft", fit(score))
        fits = align.align_image(None, None, None, None, geo, 0.375, align.AlignConf(), 10)
        assert len(fits) == kept and fits[0].corners is detected
