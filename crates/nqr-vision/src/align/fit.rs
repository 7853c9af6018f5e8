//! Fitting a raft's grid: the raft cropped from its detected corners, the vertex
//! network's peaks assigned to grid vertices, and the grid homography refitted on
//! RANSAC inliers (docs/models.md, "The alignment networks").

use nalgebra::{Matrix3, Point2};
use opencv::calib3d;
use opencv::core::{self, Mat, Vector};
use opencv::prelude::*;

use super::detect::{STRIDE, decode, raft_order};
use super::{AlignConf, cv, run3, to_input};
use crate::camera::Lens;
use crate::models::Model;
use nqr_core::Result;
use nqr_core::grid::{self, RaftGrid};

/// The vertex crop: raft frame [-margin, cols + margin] x [-margin, rows + margin] at `ppc`.
#[derive(Debug, Clone, Copy)]
pub struct CropGeometry {
    pub rows: usize,
    pub cols: usize,
    pub ppc: u32,
    pub margin: f64,
}

impl CropGeometry {
    pub fn size(&self) -> (i32, i32) {
        let up8 = |cells: f64| ((cells * f64::from(self.ppc) / 8.0).ceil() * 8.0) as i32;
        (
            up8(self.cols as f64 + 2.0 * self.margin),
            up8(self.rows as f64 + 2.0 * self.margin),
        )
    }

    /// Crop pixel centres -> raft frame.
    pub fn crop_to_raft(&self) -> Matrix3<f64> {
        let s = 1.0 / f64::from(self.ppc);
        let o = -self.margin + 0.5 * s;
        Matrix3::new(s, 0.0, o, 0.0, s, o, 0.0, 0.0, 1.0)
    }
}

/// The raft's physical corners in the raft frame, raft order.
pub fn outline(grid: &RaftGrid, border: f64) -> [Point2<f64>; 4] {
    let (c, r) = (grid.cols as f64, grid.rows as f64);
    [
        Point2::new(-border, -border),
        Point2::new(c + border, -border),
        Point2::new(c + border, r + border),
        Point2::new(-border, r + border),
    ]
}

/// How far, in cells, fitted grid `h` (raft frame to undistorted image) lies from the
/// detected corners (raft order) at the nearest corner. A grid off by a whole cell is
/// off at every corner (a guessed corner is off at one or two), from the rim and from
/// the grid's edge alike: at least 0.73 cells with a 0.375-cell rim. The box network
/// may take the edge for the rim (a dark rim on a dark tray), so the nearer counts.
fn drift(
    h: &Matrix3<f64>,
    corners: &[Point2<f64>; 4],
    grid: &RaftGrid,
    border: f64,
    cell: f64,
) -> f64 {
    let from = |frame: [Point2<f64>; 4]| {
        (0..4)
            .map(|k| (grid::apply(h, frame[k]) - corners[k]).norm())
            .fold(f64::INFINITY, f64::min)
            / cell
    };
    from(outline(grid, border)).min(from(outline(grid, 0.0)))
}

/// One raft's fitted grid, or why it was rejected.
#[derive(Debug, Clone)]
pub struct RaftFit {
    /// Raw image pixels, raft order (one of the two 180° readings).
    pub corners: [Point2<f64>; 4],
    /// Raft frame -> undistorted pixels; None when rejected.
    pub homography: Option<Matrix3<f64>>,
    /// Every grid vertex in raw pixels (raft order); empty when rejected.
    pub vertices: Vec<Point2<f64>>,
    pub inliers: usize,
    pub detected: usize,
    /// Inlier share of the grid's vertices: the raft's confidence.
    pub score: f64,
    /// Why it was rejected (empty when accepted).
    pub reason: String,
}

fn find_homography(
    src: &[Point2<f64>],
    dst: &[Point2<f64>],
    ransac_px: Option<f64>,
) -> Result<(Option<Matrix3<f64>>, Vec<bool>)> {
    let a: Vector<core::Point2d> = src.iter().map(|p| core::Point2d::new(p.x, p.y)).collect();
    let b: Vector<core::Point2d> = dst.iter().map(|p| core::Point2d::new(p.x, p.y)).collect();
    let mut mask = Mat::default();
    let (method, thr) = match ransac_px {
        Some(t) => (calib3d::RANSAC, t),
        None => (0, 3.0),
    };
    let h = calib3d::find_homography(&a, &b, &mut mask, method, thr).map_err(cv)?;
    if h.empty() {
        return Ok((None, vec![false; src.len()]));
    }
    let mut m = Matrix3::zeros();
    for r in 0..3 {
        for c in 0..3 {
            m[(r, c)] = *h.at_2d::<f64>(r as i32, c as i32).map_err(cv)?;
        }
    }
    let inl = if mask.empty() {
        vec![true; src.len()]
    } else {
        mask.data_bytes()
            .map_err(cv)?
            .iter()
            .map(|&v| v != 0)
            .collect()
    };
    Ok((Some(m), inl))
}

/// The grid fit's RANSAC threshold in cells: `conf.ransac_cells`, but at least one output
/// pixel of the vertex network (`nqr_train.align.ransac_cells`). Its sub-pixel offsets are
/// learned on the looks it was trained on; on another farm's look its peaks are only as
/// good as its output grid.
pub fn ransac_cells(conf: &AlignConf, geo: &CropGeometry) -> f64 {
    conf.ransac_cells.max(STRIDE / f64::from(geo.ppc))
}

/// Crop one detected raft, find its grid vertices and fit the grid; a rejected fit says why.
pub fn fit_raft(
    img: &Mat,
    lens: &Lens,
    corners_img_order: &[Point2<f64>; 4],
    vertex_model: &mut Model,
    geo: &CropGeometry,
    border: f64,
    conf: &AlignConf,
) -> Result<RaftFit> {
    let grid = RaftGrid::new(geo.rows, geo.cols)?;
    let corners = raft_order(corners_img_order);
    let raw = lens.distort_points(&corners)?;
    let corners_raw = [raw[0], raw[1], raw[2], raw[3]];
    let frame = outline(&grid, border);
    let h_box = grid::homography_from_4(&frame, &corners)?;
    let m = h_box * geo.crop_to_raft();
    let (w, h) = geo.size();
    let crop = lens.warp_from_raw(img, &m, w, h)?;
    let out = run3(vertex_model, &to_input(&crop)?)?;
    let seen_all: Vec<Point2<f64>> = decode(&out.view(), 0, 1, conf.vertex_threshold)
        .iter()
        .map(|p| grid::apply(&m, Point2::new(p.x, p.y)))
        .collect();
    let total = grid.vertex_count();
    let cell = (grid::apply(&h_box, Point2::new(1.0, 0.0))
        - grid::apply(&h_box, Point2::new(0.0, 0.0)))
    .norm();
    let mut fit = RaftFit {
        corners: corners_raw,
        homography: None,
        vertices: vec![],
        inliers: 0,
        detected: 0,
        score: 0.0,
        reason: String::new(),
    };
    let mut hcur = h_box;
    let mut best: Vec<((i64, i64), usize)> = vec![];
    // RANSAC draws from OpenCV's global generator: same raft, same fit, whatever ran before.
    core::set_rng_seed(0).map_err(cv)?;
    let mut inl: Vec<bool> = vec![];
    for _ in 0..conf.fit_rounds {
        let Some(inv) = hcur.try_inverse() else { break };
        best.clear();
        for (n, p) in seen_all.iter().enumerate() {
            let uv = grid::apply(&inv, *p);
            let (gu, gv) = (uv.x.round_ties_even(), uv.y.round_ties_even());
            let near = ((uv.x - gu).powi(2) + (uv.y - gv).powi(2)).sqrt() <= conf.vertex_assign;
            let inside = gu >= 0.0 && gu <= geo.cols as f64 && gv >= 0.0 && gv <= geo.rows as f64;
            let key = (gu as i64, gv as i64);
            if near && inside && !best.iter().any(|(k, _)| *k == key) {
                best.push((key, n));
            }
        }
        if best.len() < 8 {
            break;
        }
        let keys: Vec<Point2<f64>> = best
            .iter()
            .map(|((u, v), _)| Point2::new(*u as f64, *v as f64))
            .collect();
        let seen: Vec<Point2<f64>> = best.iter().map(|(_, n)| seen_all[*n]).collect();
        let (hr, mask) = find_homography(
            &keys,
            &seen,
            Some((ransac_cells(conf, geo) * cell).max(0.5)),
        )?;
        if hr.is_none() {
            break;
        }
        inl = mask;
        let (ki, si): (Vec<_>, Vec<_>) = keys
            .iter()
            .zip(&seen)
            .zip(&inl)
            .filter(|(_, k)| **k)
            .map(|((a, b), _)| (*a, *b))
            .unzip();
        match find_homography(&ki, &si, None)? {
            (Some(hl), _) => hcur = hl,
            (None, _) => break,
        }
    }
    let n_inl = inl.iter().filter(|x| **x).count();
    fit.detected = best.len();
    fit.inliers = n_inl;
    let need = conf.min_inliers * total as f64;
    if (best.len() as f64) < need {
        fit.reason = format!("only {} of {total} grid vertices found", best.len());
        return Ok(fit);
    }
    if (n_inl as f64) < need {
        fit.reason = format!("only {n_inl} of {total} grid vertices agree on one grid");
        return Ok(fit);
    }
    let drift = drift(&hcur, &corners, &grid, border, cell);
    if drift > 0.5 {
        fit.reason = format!(
            "fitted grid is {drift:.2} cells away from every detected raft corner (rim or edge)"
        );
        return Ok(fit);
    }
    let und: Vec<Point2<f64>> = (0..total)
        .map(|i| grid::apply(&hcur, grid.vertex_position(i)))
        .collect();
    fit.vertices = lens.distort_points(&und)?;
    fit.homography = Some(hcur);
    fit.score = n_inl as f64 / total as f64;
    Ok(fit)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn corners_on_the_rim_or_the_edge_fit_and_a_cell_out_do_not() {
        let grid = RaftGrid::new(8, 12).unwrap();
        // 20 px a cell, turned a little: raft frame to image.
        let (c, s) = (0.2f64.cos() * 20.0, 0.2f64.sin() * 20.0);
        let h = Matrix3::new(c, -s, 300.0, s, c, 200.0, 0.0, 0.0, 1.0);
        let at = |b: f64| outline(&grid, b).map(|p| grid::apply(&h, p));
        let cell = 20.0;
        assert!(drift(&h, &at(0.375), &grid, 0.375, cell) < 1e-9, "the rim");
        assert!(
            drift(&h, &at(0.0), &grid, 0.375, cell) < 1e-9,
            "the grid's edge"
        );
        let out = drift(&h, &at(1.375), &grid, 0.375, cell);
        assert!(
            (out - 2f64.sqrt()).abs() < 1e-9,
            "a cell out from the rim: {out}"
        );
    }
}
