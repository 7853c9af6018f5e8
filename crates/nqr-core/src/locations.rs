//! Patch locations of a pass: the rule seeders and growers share without talking.
//!
//! Pass `c` of protocol seed `s` uses the first P cells of a Fisher-Yates shuffle of
//! 0..cells driven by SplitMix64 seeded with s * 2^32 + c, sorted ascending — the
//! same rule as `python-train/nqr_train/locations.py`, pinned by shared golden values.
//! Written here rather than taken from a crate: it is ten lines, and bit-exact
//! agreement with Python matters more than anything a general RNG crate offers.

use crate::{Error, Result};

/// The default protocol seed; changing it changes every code on the farm.
pub const PROTOCOL_SEED: u64 = 20231;

/// One SplitMix64 step: the new state and the output.
pub fn splitmix64(state: u64) -> (u64, u64) {
    let state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    (state, z ^ (z >> 31))
}

/// The `patches` cell indices (ascending) of pass `c` on a raft of `cells` cells.
pub fn pass_locations(c: u32, cells: usize, patches: usize, seed: u64) -> Result<Vec<usize>> {
    if patches == 0 || patches > cells {
        return Err(Error::ConfigValue {
            key: "patches".into(),
            message: format!("must be in 1..={cells}, got {patches}"),
        });
    }
    let mut order: Vec<usize> = (0..cells).collect();
    let mut state = (seed << 32).wrapping_add(u64::from(c));
    for i in (1..cells).rev() {
        let (s, r) = splitmix64(state);
        state = s;
        let j = (r % (i as u64 + 1)) as usize;
        order.swap(i, j);
    }
    let mut out = order[..patches].to_vec();
    out.sort_unstable();
    Ok(out)
}

/// Index of the same physical cell when the raft is read turned 180°.
pub fn rotated_180(cell: usize, rows: usize, cols: usize) -> usize {
    rows * cols - 1 - cell
}

#[cfg(test)]
mod tests {
    use super::*;

    // Golden values printed by python-train (nqr_train.locations); both sides test them.
    #[test]
    fn matches_the_python_rule_bit_for_bit() {
        assert_eq!(
            splitmix64(0),
            (0x9E37_79B9_7F4A_7C15, 0xE220_A839_7B1D_CDAF)
        );
        assert_eq!(
            pass_locations(0, 96, 22, PROTOCOL_SEED).unwrap(),
            [
                3, 5, 7, 8, 11, 14, 19, 24, 29, 32, 38, 41, 42, 43, 45, 52, 54, 61, 63, 67, 68, 92
            ]
        );
        assert_eq!(
            pass_locations(5, 96, 22, PROTOCOL_SEED).unwrap(),
            [
                11, 12, 19, 22, 27, 29, 30, 34, 41, 43, 47, 53, 56, 63, 68, 77, 79, 80, 81, 82, 86,
                93
            ]
        );
        assert_eq!(pass_locations(3, 10, 4, 7).unwrap(), [0, 3, 7, 8]);
    }

    #[test]
    fn impossible_patch_counts_are_refused() {
        assert!(pass_locations(0, 96, 0, PROTOCOL_SEED).is_err());
        assert!(pass_locations(0, 96, 97, PROTOCOL_SEED).is_err());
        assert_eq!(
            pass_locations(0, 96, 96, PROTOCOL_SEED).unwrap(),
            (0..96).collect::<Vec<_>>()
        );
    }

    #[test]
    fn rotation_is_an_involution() {
        for c in 0..96 {
            assert_eq!(rotated_180(rotated_180(c, 8, 12), 8, 12), c);
        }
        assert_eq!(rotated_180(0, 8, 12), 95);
    }
}
