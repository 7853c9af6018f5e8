//! `nqr-grower layout`: the bench's slot centres, measured from captures of a full
//! bench by this robot's camera, for `[bench_layout] centres_px`. A regular grid of
//! `pitch_px` is what a straight-on pinhole camera sees; a fisheye squeezes the outer
//! slots and a tilted mount the far ones, and a raft nearer another slot's grid point
//! than its own is announced in the wrong slot, or dropped as a second raft in one.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use nqr_vision::camera::Lens;
use nqr_vision::pipeline::{BENCH_RAFTS, Pipeline};

use crate::GrowerConfig;
use crate::config::raft_centre;

/// Slot centres measured from one or more captures.
#[derive(Debug)]
pub struct Measured {
    pub rows: u32,
    pub cols: u32,
    /// Row-major, raw image pixels: the mean over the captures.
    pub centres: Vec<[f64; 2]>,
    /// The farthest any capture's raft lay from its slot's mean centre, in pixels.
    pub spread_px: f64,
    pub images: Vec<PathBuf>,
}

impl Measured {
    /// The `[bench_layout]` table to paste into the grower's configuration.
    pub fn toml(&self) -> String {
        let centres: Vec<String> = self
            .centres
            .iter()
            .map(|c| format!("[{:.1}, {:.1}]", c[0], c[1]))
            .collect();
        format!(
            "# nqr-grower layout: {} x {} slot centres from {} capture(s), which agree to {:.1} px.\n\
             # Replace the [bench_layout] table of the grower's configuration with this one.\n\
             [bench_layout]\nrows = {}\ncols = {}\ncentres_px = [\n  {},\n]\n",
            self.rows,
            self.cols,
            self.images.len(),
            self.spread_px,
            self.rows,
            self.cols,
            centres.join(",\n  ")
        )
    }
}

/// One capture's raft centres in slot order, row-major: the rafts sorted by y into
/// `rows` rows of `cols`, each row by x. The rows must stand clearly apart: each
/// spans less in y than half the distance to the next (a camera turned so far that
/// they do not has no row-major order to give).
pub fn order(rows: u32, cols: u32, centres: &[[f64; 2]]) -> Result<Vec<[f64; 2]>, String> {
    let (r, c) = (rows as usize, cols as usize);
    if centres.len() != r * c {
        return Err(format!(
            "{} rafts with a fitted grid; a full bench of {rows} x {cols} has {}: use a capture of a full bench",
            centres.len(),
            r * c
        ));
    }
    let mut by_y = centres.to_vec();
    by_y.sort_by(|a, b| a[1].total_cmp(&b[1]));
    // Each row's height span and mean height (sorted by y, a row's span is last - first).
    let rows_y: Vec<(f64, f64)> = by_y
        .chunks(c)
        .map(|row| {
            (
                row[c - 1][1] - row[0][1],
                row.iter().map(|p| p[1]).sum::<f64>() / c as f64,
            )
        })
        .collect();
    for (a, b) in rows_y.iter().zip(rows_y.iter().skip(1)) {
        let half = (b.1 - a.1) / 2.0;
        if a.0.max(b.0) >= half {
            return Err(format!(
                "the bench's rows cannot be told apart by height (one spans {:.0} px, rows lie {:.0} px apart): \
                 is the camera turned, or rows and cols the wrong way round?",
                a.0.max(b.0),
                2.0 * half
            ));
        }
    }
    for row in by_y.chunks_mut(c) {
        row.sort_by(|a, b| a[0].total_cmp(&b[0]));
    }
    Ok(by_y)
}

/// The mean of several captures' slot centres, and how far the farthest lay from it.
/// Captures that disagree by more than a third of the closest two slots' distance
/// are refused: a raft moved, or the camera did.
pub fn combine(per_image: &[Vec<[f64; 2]>]) -> Result<(Vec<[f64; 2]>, f64), String> {
    let n = per_image.len() as f64;
    let slots = per_image.first().map_or(0, Vec::len);
    let mean: Vec<[f64; 2]> = (0..slots)
        .map(|s| {
            let sum = per_image
                .iter()
                .fold([0.0, 0.0], |a, c| [a[0] + c[s][0], a[1] + c[s][1]]);
            [sum[0] / n, sum[1] / n]
        })
        .collect();
    let dist = |a: &[f64; 2], b: &[f64; 2]| (a[0] - b[0]).hypot(a[1] - b[1]);
    let spread = per_image
        .iter()
        .flat_map(|c| c.iter().zip(&mean).map(|(p, m)| dist(p, m)))
        .fold(0.0, f64::max);
    let closest = (0..slots)
        .flat_map(|i| (0..i).map(move |j| (i, j)))
        .map(|(i, j)| dist(&mean[i], &mean[j]))
        .fold(f64::INFINITY, f64::min);
    if spread > closest / 3.0 {
        return Err(format!(
            "the captures disagree: a raft lies {spread:.0} px from its slot's mean centre, \
             and the closest two slots are {closest:.0} px apart (did a raft or the camera move?)"
        ));
    }
    Ok((mean, spread))
}

/// Align each capture with the grower's models and lens, and measure the slot centres
/// (rows and cols from the configuration's `bench_layout`).
pub fn measure(cfg: &GrowerConfig, images: &[PathBuf]) -> anyhow::Result<Measured> {
    let (rows, cols) = (cfg.bench_layout.rows, cfg.bench_layout.cols);
    if (rows * cols) as usize > BENCH_RAFTS {
        bail!(
            "bench_layout is {rows} x {cols} slots, and the grower finds at most {BENCH_RAFTS} rafts in a capture"
        );
    }
    let (mut pipe, mut lens, _) = crate::encode::open(cfg)?;
    let mut per_image = vec![];
    for image in images {
        per_image.push(centres_of(&mut pipe, &mut lens, image, rows, cols)?);
    }
    if per_image.is_empty() {
        bail!("no capture given");
    }
    let (centres, spread_px) = combine(&per_image).map_err(anyhow::Error::msg)?;
    Ok(Measured {
        rows,
        cols,
        centres,
        spread_px,
        images: images.to_vec(),
    })
}

fn centres_of(
    pipe: &mut Pipeline,
    lens: &mut Lens,
    image: &Path,
    rows: u32,
    cols: u32,
) -> anyhow::Result<Vec<[f64; 2]>> {
    let (rafts, _) = pipe.process_file(image, lens)?;
    let centres: Vec<[f64; 2]> = rafts
        .iter()
        .filter(|r| r.accepted())
        .map(|r| raft_centre(&r.fit))
        .collect();
    order(rows, cols, &centres)
        .map_err(anyhow::Error::msg)
        .with_context(|| format!("{}", image.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_bench_is_ordered_row_major_whatever_order_the_rafts_were_found_in() {
        // A fisheye's bench: the outer slots pulled in, the rows bowed.
        let want = vec![
            [150.0, 260.0],
            [420.0, 230.0],
            [640.0, 222.0],
            [860.0, 230.0],
            [1130.0, 260.0],
            [150.0, 470.0],
            [420.0, 500.0],
            [640.0, 508.0],
            [860.0, 500.0],
            [1130.0, 470.0],
        ];
        let mut found = want.clone();
        found.reverse();
        found.swap(2, 7);
        assert_eq!(order(2, 5, &found).unwrap(), want);
    }

    #[test]
    fn a_bench_that_is_not_full_or_has_no_rows_is_refused() {
        let e = order(2, 5, &[[1.0, 2.0]; 9]).unwrap_err();
        assert!(e.contains("9 rafts") && e.contains("full bench"), "{e}");
        // Turned 90 degrees: five rows of two, read as two rows of five.
        let turned: Vec<[f64; 2]> = (0..10)
            .map(|i| {
                [
                    300.0 + 300.0 * f64::from(i % 2),
                    100.0 + 130.0 * f64::from(i / 2),
                ]
            })
            .collect();
        let e = order(2, 5, &turned).unwrap_err();
        assert!(e.contains("cannot be told apart"), "{e}");
        assert_eq!(order(5, 2, &turned).unwrap().len(), 10);
    }

    #[test]
    fn captures_are_averaged_and_ones_that_disagree_refused() {
        let a = vec![[100.0, 100.0], [400.0, 100.0]];
        let b = vec![[104.0, 100.0], [400.0, 106.0]];
        let (mean, spread) = combine(&[a.clone(), b]).unwrap();
        assert_eq!(mean, vec![[102.0, 100.0], [400.0, 103.0]]);
        assert!((spread - 3.0).abs() < 1e-9, "{spread}");
        let moved = vec![[280.0, 100.0], [400.0, 100.0]];
        assert!(combine(&[a, moved]).unwrap_err().contains("disagree"));
    }

    #[test]
    fn the_measured_table_is_a_layout_the_grower_reads_back() {
        let m = Measured {
            rows: 1,
            cols: 2,
            centres: vec![[100.04, 200.0], [400.0, 210.5]],
            spread_px: 1.25,
            images: vec!["a.jpg".into()],
        };
        let text = m.toml();
        #[derive(serde::Deserialize)]
        struct T {
            bench_layout: crate::config::BenchLayout,
        }
        let t: T = nqr_node::config::parse_toml(&text).unwrap();
        assert_eq!(
            t.bench_layout.centres_px,
            Some(vec![[100.0, 200.0], [400.0, 210.5]])
        );
        assert_eq!(t.bench_layout.slot([390.0, 190.0], 1280, 720), 1);
        assert!(
            text.contains("agree to 1.2 px") || text.contains("agree to 1.3 px"),
            "{text}"
        );
    }
}
