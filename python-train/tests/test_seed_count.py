"""Seeds per detector peak from the density channel: the same rule as nqr-seeder's
`seeds_per_peak` (crates/nqr-seeder/src/growth.rs has the same case)."""

import numpy as np

from nqr_train.evaluate import seeds_per_peak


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
