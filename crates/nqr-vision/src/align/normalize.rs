//! The last step of every alignment: a raft homography (raft frame -> undistorted
//! pixels) turned into the normalized raft image, sampled from the raw image through
//! the lens in one interpolation; and that homography from labelled vertices (how
//! training rafts are cut).

use nalgebra::{Matrix3, Point2};
use opencv::core::Mat;

use crate::camera::Lens;
use nqr_core::grid::{self, RaftGrid};
use nqr_core::{Error, Result};

/// Normalized raft pixel centres -> raft frame: cell corners at -0.5 and cell_px - 0.5.
pub fn normalized_to_raft(cell_px: u32) -> Matrix3<f64> {
    let s = 1.0 / f64::from(cell_px);
    Matrix3::new(s, 0.0, 0.5 * s, 0.0, s, 0.5 * s, 0.0, 0.0, 1.0)
}

/// Raw image + raft homography (raft frame -> undistorted pixels) -> normalized raft image,
/// `cols * cell_px` x `rows * cell_px`, same type as the image.
pub fn normalize(
    img: &Mat,
    lens: &Lens,
    h_raft: &Matrix3<f64>,
    grid: &RaftGrid,
    cell_px: u32,
) -> Result<Mat> {
    let (w, h) = (grid.cols as u32 * cell_px, grid.rows as u32 * cell_px);
    lens.warp_from_raw(
        img,
        &(h_raft * normalized_to_raft(cell_px)),
        w as i32,
        h as i32,
    )
}

/// The homography of a labelled raft: least squares over all its vertices (raw pixels,
/// raft order), in the undistorted image.
pub fn raft_from_label_vertices(
    lens: &Lens,
    vertices: &[[f64; 2]],
    grid: &RaftGrid,
) -> Result<Matrix3<f64>> {
    grid.check_vertices(vertices.len())?;
    let raw: Vec<Point2<f64>> = vertices.iter().map(|v| Point2::new(v[0], v[1])).collect();
    let und = lens.undistort_points(&raw)?;
    let frame: Vec<Point2<f64>> = (0..grid.vertex_count())
        .map(|i| grid.vertex_position(i))
        .collect();
    grid::fit_homography(&frame, &und).map_err(|e| Error::Geometry(format!("labelled grid: {e}")))
}
