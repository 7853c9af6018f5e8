//! Property tests of the alignment's pure steps: whatever the network outputs, they
//! answer (no panic) and keep their invariants.

use ndarray::Array3;
use nqr_vision::align::{Peak, STRONG_PEAK, decode, group_corners};
use proptest::prelude::*;

proptest! {
    #[test]
    fn heatmap_decoding_never_panics(h in 1usize..12, w in 1usize..12, values in prop::collection::vec(-8.0f32..8.0, 3 * 144), thr in 0.0f64..1.0) {
        let out = Array3::from_shape_fn((3, h, w), |(k, i, j)| values[k * 144 + i * 12 + j]);
        let peaks = decode(&out.view(), 0, 1, thr);
        prop_assert!(peaks.iter().all(|p| p.score > thr && p.x.is_finite() && p.y.is_finite()));
        prop_assert!(peaks.windows(2).all(|w| w[0].score >= w[1].score));
    }

    #[test]
    fn corner_grouping_uses_each_peak_once(pts in prop::collection::vec((0.0f64..400.0, 0.0f64..300.0, 0.3f64..1.0), 0..24)) {
        let mut corners: [Vec<Peak>; 4] = Default::default();
        for (n, &(x, y, score)) in pts.iter().enumerate() {
            corners[n % 4].push(Peak { x, y, score });
        }
        let groups = group_corners(&corners, 1.45, 1.35, f64::INFINITY, None, STRONG_PEAK);
        let mut seen = std::collections::HashSet::new();
        for (q, _) in &groups {
            for p in q {
                // A corner guessed from three seen ones is new; a seen one is used once.
                if pts.iter().any(|&(x, y, _)| x == p.x && y == p.y) {
                    prop_assert!(seen.insert((p.x.to_bits(), p.y.to_bits())));
                }
            }
        }
    }
}
