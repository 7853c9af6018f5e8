"""Seeds per detector peak from the density channel: the same rule as nqr-seeder's
`seeds_per_peak` and `seed_points` (crates/nqr-seeder/src/growth.rs has the same cases)."""

import numpy as np

from nqr_train.evaluate import seed_points, seeds_per_peak


def test_a_peak_counts_the_density_nearest_to_it():
    out = np.zeros((4, 12, 12), np.float32)
    # Three seeds on one another at (3, 3), one alone at (8, 8).
    out[3, 3, 3], out[3, 3, 4], out[3, 4, 4] = 2.0, 0.6, 0.4
    out[3, 8, 8], out[3, 7, 7] = 0.7, 0.3
    out[3, 5, 5] = -0.5  # negative density is no seed
    rc = np.array([[3, 3], [8, 8]])
    assert seeds_per_peak(out, rc).tolist() == [3, 1]
    # A pixel as near to both peaks counts for the first.
    out2 = np.zeros((4, 12, 12), np.float32)
    out2[3, 5, 5] = 2.0
    assert seeds_per_peak(out2, np.array([[3, 5], [7, 5]])).tolist() == [2, 1]
    # Without a density channel every peak is one seed.
    assert seeds_per_peak(out[:3], rc).tolist() == [1, 1]


def test_a_pile_spreads_over_its_density():
    # The case of nqr-seeder's `a_pile_spreads_over_its_density`: three seeds on the
    # peak at output (3, 3), one pixel-pair right and one down; a lone peak at (9, 9).
    out = np.zeros((4, 12, 12), np.float32)
    out[0, 3, 3] = out[0, 9, 9] = 4.0
    out[1, 9, 9] = 0.25  # sub-pixel offset of the lone peak
    out[3, 3, 3] = out[3, 3, 5] = out[3, 5, 3] = 1.0
    out[3, 9, 9] = 0.9
    pts = seed_points(out, 0.5)
    want = [(6.5, 6.5), (10.5, 6.5), (6.5, 10.5), (19.0, 18.5)]
    np.testing.assert_allclose(pts, want, atol=1e-3)
