"""The shared test vectors (tests/vectors/): Python still answers every case as when
they were made; `cargo test` (crates/nqr-vision/tests/vectors.rs, and for the policy
crates/nqr-core/tests/policy_vectors.rs and seedplant_vectors.rs) checks Rust does too."""

import json
from pathlib import Path

import numpy as np

from nqr_train import seedplant, seeds
from nqr_train.align import (
    Lens,
    apply_h,
    bench_guesses,
    decode,
    grid_points,
    group_corners,
    largest_raft,
    raft_from_label_vertices,
    raw_maps,
)
from nqr_train.evaluate import replay_policy
from nqr_train.vectors import VECTORS

VECTORS_DIR = Path(__file__).resolve().parent / "vectors"


def _cases(name: str) -> list[dict]:
    return json.loads((VECTORS_DIR / f"{name}.json").read_text())["cases"]


def test_every_algorithm_has_committed_vectors():
    for name in VECTORS:
        assert (VECTORS_DIR / f"{name}.json").is_file(), f"run python -m nqr_train.vectors ({name})"


def test_corners_group_as_the_vectors_say():
    cases = json.loads((VECTORS_DIR / "group_corners.json").read_text())["cases"]
    assert len(cases) >= 50
    for n, c in enumerate(cases):
        peaks = [np.array(p, dtype=np.float64).reshape(-1, 3) for p in c["corners"]]
        max_side = np.inf if c["max_side"] is None else c["max_side"]
        size = tuple(c["size"]) if c["size"] else None
        got = group_corners(peaks, c["aspect"], c["aspect_tol"], max_side, size, c["strong"])
        assert len(got) == len(c["rafts"]), n
        for (q, s), w in zip(got, c["rafts"], strict=True):
            assert abs(s - w["score"]) < 1e-9, n
            np.testing.assert_allclose(np.asarray(q, float), w["corners"], atol=1e-6, err_msg=str(n))


def test_a_lone_raft_is_found_as_the_vectors_say():
    cases = _cases("largest_raft")
    assert len(cases) >= 50 and sum(c["raft"] is None for c in cases) >= 3
    for n, c in enumerate(cases):
        peaks = [np.array(p, dtype=np.float64).reshape(-1, 3) for p in c["corners"]]
        got = largest_raft(peaks, c["aspect"], c["aspect_tol"])
        if c["raft"] is None:
            assert got is None, n
            continue
        assert abs(got[1] - c["raft"]["score"]) < 1e-9, n
        np.testing.assert_allclose(got[0], c["raft"]["corners"], atol=1e-6, err_msg=str(n))


def test_bench_holes_are_guessed_as_the_vectors_say():
    cases = _cases("bench_guesses")
    assert len(cases) >= 50 and sum(len(c["guesses"]) > 0 for c in cases) >= 10
    for n, c in enumerate(cases):
        peaks = [np.array(p, dtype=np.float64).reshape(-1, 3) for p in c["peaks"]]
        rafts = [(np.array(r["corners"]), r["score"]) for r in c["rafts"]]
        got = bench_guesses(peaks, tuple(c["size"]), rafts, c["most"])
        assert len(got) == len(c["guesses"]), n
        for g, w in zip(got, c["guesses"], strict=True):
            np.testing.assert_allclose(g, w, atol=1e-6, err_msg=str(n))


def test_distances_fuse_as_the_vectors_say():
    from nqr_train.adapt import fused

    cases = _cases("fused")
    assert len(cases) >= 10
    dec = lambda a: np.array([[np.inf if x is None else x for x in r] for r in a], float)  # noqa: E731
    for n, c in enumerate(cases):
        codes, sp = dec(c["codes"]), dec(c["seed_plant"])
        got = fused(codes, sp, np.ones(codes.shape, bool))
        np.testing.assert_allclose(got, dec(c["fused"]), rtol=0, atol=1e-9, err_msg=str(n))


def test_weights_are_learned_as_the_vectors_say():
    from nqr_train.adapt import learned_weights

    cases = _cases("fused_weights")
    assert len(cases) >= 10 and any(c["weights"] == [1.0, 1.0] for c in cases)
    for n, c in enumerate(cases):
        agree = np.array(c["agree"], bool).reshape(-1, 2)
        np.testing.assert_allclose(learned_weights(agree), c["weights"], rtol=0, atol=1e-12, err_msg=str(n))


def test_labelled_grids_fit_as_the_vectors_say():
    cases = _cases("fit_grid")
    assert len(cases) >= 20
    for n, c in enumerate(cases):
        lens = Lens.from_calibration(c["calibration"])
        raw = np.array(c["vertices"], np.float64)
        np.testing.assert_allclose(lens.undistort_points(raw), c["undistorted"], atol=1e-6, err_msg=str(n))
        H = raft_from_label_vertices(lens, raw, c["rows"], c["cols"])
        got = apply_h(H, grid_points(c["rows"], c["cols"]))
        np.testing.assert_allclose(got, c["fitted_vertices"], atol=1e-6, err_msg=str(n))


def test_seeds_read_off_the_detector_as_the_vectors_say():
    cases = _cases("seed_points")
    assert len(cases) >= 20
    for n, c in enumerate(cases):
        out = np.array(c["output"], np.float32)
        got = seeds.seed_points(out, c["threshold"])
        np.testing.assert_allclose(got.reshape(-1, 2), np.reshape(c["seeds"], (-1, 2)), atol=1e-6, err_msg=str(n))
        det, rc = decode(out, 0, 1, c["counter_threshold"])
        logits = np.array(c["logits"], np.float32).reshape(len(rc), seeds.MAX_COUNT + 1)
        got = seeds.counted_points(out, det[:, :2], rc, logits, c["pile_bias"])
        want = np.reshape(c["counted_seeds"], (-1, 2))
        np.testing.assert_allclose(got.reshape(-1, 2), want, atol=1e-6, err_msg=str(n))


def _setting(v):
    return float(v) if isinstance(v, str) else v  # "inf" / "-inf": JSON has no infinities


def test_the_policy_replay_decides_as_the_vectors_say():
    cases = _cases("policy")
    assert len(cases) >= 20
    for n, c in enumerate(cases):
        d = np.array(c["distances"], np.float64)  # null -> nan: no answer, as inf
        d = np.where(np.isnan(d), np.inf, d).astype(np.float32)
        dims = [16] * c["passes_16"] + [128] * c["passes_128"]
        r = replay_policy(list(d), _setting(c["alpha"]), _setting(c["contention"]), dims)
        for s, want in enumerate(c["decisions"]):
            assert r["passes"][s] == want["passes"], (n, s)
            asked = [np.flatnonzero(a[s]).tolist() for a in r["asked"][: r["passes"][s]]]
            assert asked == want["asked"], (n, s)
            assert r["floats"][s] == want["floats"], (n, s)
            row = r["distance"][s]
            best = int(np.argmin(row)) if np.isfinite(row).any() else None
            assert best == want["best"], (n, s)
            if best is not None:
                assert abs(float(row[best]) - want["distance"]) < 1e-9, (n, s)


def test_seed_plant_patterns_and_distances_are_the_vectors():
    cases = _cases("seedplant")
    assert len(cases) >= 20
    for n, c in enumerate(cases):
        rows, cols = c["rows"], c["cols"]
        sp = seedplant.seed_pattern(np.array(c["seeds"]).reshape(-1, 2), rows, cols)
        assert (sp is None) == (c["seed_pattern"] is None), n
        if sp is not None:
            np.testing.assert_allclose(sp, c["seed_pattern"], atol=2e-6, err_msg=str(n))
        pps = [seedplant.plant_pattern(np.array(s), rows, cols) for s in c["shares"]]
        if c["first_plant_pattern"] is not None:
            np.testing.assert_allclose(pps[0], c["first_plant_pattern"], atol=2e-6, err_msg=str(n))
        for pp, want in zip(pps, c["distances"], strict=True):
            if want is None:
                assert sp is None or pp is None, n
            else:
                d, turned = seedplant.distance(sp, pp)
                assert abs(d - want[0]) < 1e-9 and turned == want[1], n


def test_soil_contrast_marks_the_plant_pixels_of_the_vectors():
    cases = _cases("soil_contrast")
    assert len(cases) >= 8
    for n, c in enumerate(cases):
        rows, cols, px = c["rows"], c["cols"], c["cell_px"]
        img = np.frombuffer(bytes.fromhex(c["bgr_hex"]), np.uint8).reshape(rows * px, cols * px, 3)
        got = seedplant.mask_shares(seedplant.soil_contrast_mask(img, px), rows, cols)
        np.testing.assert_allclose(got, c["shares"], atol=1e-6, err_msg=str(n))


def test_both_lens_models_undistort_and_warp_as_the_vectors_say():
    cases = _cases("lens")
    assert len(cases) >= 20 and {c["calibration"]["model"] for c in cases} == {"opencv-pinhole", "opencv-fisheye"}
    for n, c in enumerate(cases):
        lens = Lens.from_calibration(c["calibration"])
        assert np.abs(lens.P - np.array(c["P"])).max() < 1e-9, n
        assert list(lens.und_size) == c["size"], n
        und = lens.undistort_points(np.array(c["raw"]))
        assert np.abs(und - np.array(c["undistorted"])).max() < 1e-6, n
        assert np.abs(lens.distort_points(und) - np.array(c["raw"])).max() < 1e-2, n  # 30 iterations
        mx, my = raw_maps(lens, np.array(c["H"]), (300, 200))
        got = [[mx[y, x], my[y, x]] for x, y in c["out"]]
        assert np.abs(np.array(got) - np.array(c["maps"])).max() < 1e-3, n
