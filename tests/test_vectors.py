"""The shared test vectors (tests/vectors/): Python still answers every case as when
they were made; `cargo test` (crates/nqr-vision/tests/vectors.rs) checks Rust does too."""

import json
from pathlib import Path

import numpy as np

from nqr_train.align import group_corners
from nqr_train.vectors import VECTORS

VECTORS_DIR = Path(__file__).resolve().parent / "vectors"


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
        got = group_corners(peaks, c["aspect"], c["aspect_tol"], max_side, size)
        assert len(got) == len(c["rafts"]), n
        for (q, s), w in zip(got, c["rafts"], strict=True):
            assert abs(s - w["score"]) < 1e-9, n
            np.testing.assert_allclose(np.asarray(q, float), w["corners"], atol=1e-6, err_msg=str(n))
