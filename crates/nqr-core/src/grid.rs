//! The geometry of a raft's grid: vertices, cells, the 180° turn, cell homographies,
//! and the 5 x 5 sub-patches of the growth analysis.
//!
//! Conventions match the dataset (docs/dataset.md): vertex (r, c) has index
//! r * (cols + 1) + c and raft-frame position (u, v) = (c, r) in cell widths; a
//! cell's corners are listed top-left, top-right, bottom-right, bottom-left.

use nalgebra::{Matrix3, Point2, SMatrix, SVector, Vector3};

use crate::{Error, Result};

/// The paper's sub-patch grid per cell (§III, seed-growth analysis).
pub const SUBPATCHES: usize = 5;

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RaftGrid {
    pub rows: usize,
    pub cols: usize,
}

impl RaftGrid {
    pub fn new(rows: usize, cols: usize) -> Result<Self> {
        if rows == 0 || cols == 0 || rows > 1000 || cols > 1000 {
            return Err(Error::Grid {
                rows,
                cols,
                message: "rows and cols must be between 1 and 1000".into(),
            });
        }
        Ok(Self { rows, cols })
    }

    pub fn vertex_count(&self) -> usize {
        (self.rows + 1) * (self.cols + 1)
    }

    pub fn cell_count(&self) -> usize {
        self.rows * self.cols
    }

    pub fn vertex_index(&self, r: usize, c: usize) -> usize {
        debug_assert!(r <= self.rows && c <= self.cols);
        r * (self.cols + 1) + c
    }

    /// Vertex indices of cell (r, c): top-left, top-right, bottom-right, bottom-left.
    pub fn cell_vertices(&self, r: usize, c: usize) -> [usize; 4] {
        [
            self.vertex_index(r, c),
            self.vertex_index(r, c + 1),
            self.vertex_index(r + 1, c + 1),
            self.vertex_index(r + 1, c),
        ]
    }

    /// Raft-frame position of vertex `i`.
    pub fn vertex_position(&self, i: usize) -> Point2<f64> {
        Point2::new((i % (self.cols + 1)) as f64, (i / (self.cols + 1)) as f64)
    }

    /// Index of vertex `i` when the raft is read from the opposite corner (turned 180°).
    pub fn rotated_180(&self, i: usize) -> usize {
        self.vertex_count() - 1 - i
    }

    /// A vertex list of the raft turned 180°: the same list read backwards.
    pub fn rotate_vertices_180<T: Clone>(&self, vertices: &[T]) -> Result<Vec<T>> {
        self.check_vertices(vertices.len())?;
        Ok(vertices.iter().rev().cloned().collect())
    }

    pub fn check_vertices(&self, n: usize) -> Result<()> {
        if n != self.vertex_count() {
            return Err(Error::Grid {
                rows: self.rows,
                cols: self.cols,
                message: format!("expected {} vertices, got {n}", self.vertex_count()),
            });
        }
        Ok(())
    }

    /// Homography from cell (r, c)'s square in a normalized raft image of `cell_px`
    /// pixels per cell (pixel centres at integers, corners at -0.5 and cell_px - 0.5)
    /// to the image, given the image positions of all vertices.
    pub fn cell_to_image(
        &self,
        vertices: &[Point2<f64>],
        r: usize,
        c: usize,
        cell_px: u32,
    ) -> Result<Matrix3<f64>> {
        self.check_vertices(vertices.len())?;
        let s = cell_px as f64;
        let square = [
            Point2::new(-0.5, -0.5),
            Point2::new(s - 0.5, -0.5),
            Point2::new(s - 0.5, s - 0.5),
            Point2::new(-0.5, s - 0.5),
        ];
        let quad = self.cell_vertices(r, c).map(|i| vertices[i]);
        homography_from_4(&square, &quad)
    }
}

/// The homography mapping four points exactly onto four others (no three collinear).
pub fn homography_from_4(src: &[Point2<f64>; 4], dst: &[Point2<f64>; 4]) -> Result<Matrix3<f64>> {
    let mut a = SMatrix::<f64, 8, 8>::zeros();
    let mut b = SVector::<f64, 8>::zeros();
    for k in 0..4 {
        let (x, y) = (src[k].x, src[k].y);
        let (u, v) = (dst[k].x, dst[k].y);
        let r0 = 2 * k;
        a.row_mut(r0)
            .copy_from_slice(&[x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y]);
        a.row_mut(r0 + 1)
            .copy_from_slice(&[0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y]);
        b[r0] = u;
        b[r0 + 1] = v;
    }
    let h = a
        .lu()
        .solve(&b)
        .ok_or_else(|| degenerate("four points are degenerate (three collinear?)"))?;
    if !h.iter().all(|x| x.is_finite()) {
        return Err(degenerate("homography is not finite"));
    }
    Ok(Matrix3::new(
        h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], 1.0,
    ))
}

/// Least-squares homography (normalized DLT) from n >= 4 correspondences.
pub fn fit_homography(src: &[Point2<f64>], dst: &[Point2<f64>]) -> Result<Matrix3<f64>> {
    if src.len() != dst.len() || src.len() < 4 {
        return Err(degenerate("need at least 4 point pairs of equal count"));
    }
    let (ts, ps) = normalizing_transform(src);
    let (td, pd) = normalizing_transform(dst);
    let n = src.len();
    let mut a = nalgebra::DMatrix::<f64>::zeros(2 * n, 9);
    for k in 0..n {
        let (x, y) = (ps[k].x, ps[k].y);
        let (u, v) = (pd[k].x, pd[k].y);
        a.row_mut(2 * k)
            .copy_from_slice(&[-x, -y, -1.0, 0.0, 0.0, 0.0, u * x, u * y, u]);
        a.row_mut(2 * k + 1)
            .copy_from_slice(&[0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v]);
    }
    // The solution is the right singular vector of the smallest singular value.
    let ata = a.transpose() * &a;
    let eig = ata.symmetric_eigen();
    let (imin, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|x, y| x.1.total_cmp(y.1))
        .ok_or_else(|| degenerate("no eigenvalues"))?;
    let h = eig.eigenvectors.column(imin);
    let hn = Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]);
    let td_inv = td
        .try_inverse()
        .ok_or_else(|| degenerate("points coincide"))?;
    let full = td_inv * hn * ts;
    if full[(2, 2)].abs() < 1e-12 || !full.iter().all(|x| x.is_finite()) {
        return Err(degenerate("points are degenerate"));
    }
    Ok(full / full[(2, 2)])
}

/// Apply a homography to a point.
pub fn apply(h: &Matrix3<f64>, p: Point2<f64>) -> Point2<f64> {
    let q = h * Vector3::new(p.x, p.y, 1.0);
    Point2::new(q.x / q.z, q.y / q.z)
}

fn normalizing_transform(pts: &[Point2<f64>]) -> (Matrix3<f64>, Vec<Point2<f64>>) {
    let n = pts.len() as f64;
    let (mx, my) = pts
        .iter()
        .fold((0.0, 0.0), |(a, b), p| (a + p.x / n, b + p.y / n));
    let d = pts
        .iter()
        .map(|p| ((p.x - mx).powi(2) + (p.y - my).powi(2)).sqrt())
        .sum::<f64>()
        / n;
    let s = if d > 1e-12 {
        std::f64::consts::SQRT_2 / d
    } else {
        1.0
    };
    let t = Matrix3::new(s, 0.0, -s * mx, 0.0, s, -s * my, 0.0, 0.0, 1.0);
    let out = pts
        .iter()
        .map(|p| Point2::new(s * (p.x - mx), s * (p.y - my)))
        .collect();
    (t, out)
}

fn degenerate(message: &str) -> Error {
    Error::Geometry(message.into())
}

/// Where a raft-frame point falls: its cell, its 5 x 5 sub-patch, and the l1 distance
/// `r` of that sub-patch from the centre one (the paper's r; r <= 1 is "centre").
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SubPatch {
    pub row: usize,
    pub col: usize,
    pub sub_row: usize,
    pub sub_col: usize,
    pub r: usize,
}

impl RaftGrid {
    /// The sub-patch of raft-frame point (u, v); None outside the grid.
    pub fn subpatch(&self, u: f64, v: f64) -> Option<SubPatch> {
        if !(u >= 0.0 && v >= 0.0 && u < self.cols as f64 && v < self.rows as f64) {
            return None;
        }
        let (col, row) = (u.floor() as usize, v.floor() as usize);
        let n = SUBPATCHES as f64;
        let sub_col = (((u - col as f64) * n) as usize).min(SUBPATCHES - 1);
        let sub_row = (((v - row as f64) * n) as usize).min(SUBPATCHES - 1);
        let mid = SUBPATCHES / 2;
        let r = sub_col.abs_diff(mid) + sub_row.abs_diff(mid);
        Some(SubPatch {
            row,
            col,
            sub_row,
            sub_col,
            r,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid() -> RaftGrid {
        RaftGrid::new(8, 12).unwrap()
    }

    #[test]
    fn counts_and_indices_follow_the_dataset_convention() {
        let g = grid();
        assert_eq!(g.vertex_count(), 117);
        assert_eq!(g.cell_count(), 96);
        assert_eq!(g.vertex_index(1, 0), 13);
        assert_eq!(g.vertex_position(13), Point2::new(0.0, 1.0));
        assert_eq!(g.cell_vertices(0, 0), [0, 1, 14, 13]);
    }

    #[test]
    fn zero_sized_grid_is_rejected() {
        assert!(RaftGrid::new(0, 12).is_err());
    }

    #[test]
    fn turning_180_maps_each_vertex_to_the_point_reflected_through_the_centre() {
        let g = grid();
        for i in 0..g.vertex_count() {
            let p = g.vertex_position(i);
            let q = g.vertex_position(g.rotated_180(i));
            assert_eq!((p.x + q.x, p.y + q.y), (12.0, 8.0));
            assert_eq!(g.rotated_180(g.rotated_180(i)), i);
        }
        let v: Vec<usize> = (0..g.vertex_count()).collect();
        let turned = g.rotate_vertices_180(&v).unwrap();
        assert_eq!(turned[0], 116);
        assert!(g.rotate_vertices_180(&v[..10]).is_err());
    }

    #[test]
    fn four_point_homography_maps_corners_exactly() {
        let src = [
            Point2::new(0.0, 0.0),
            Point2::new(1.0, 0.0),
            Point2::new(1.0, 1.0),
            Point2::new(0.0, 1.0),
        ];
        let dst = [
            Point2::new(10.0, 20.0),
            Point2::new(50.0, 22.0),
            Point2::new(48.0, 61.0),
            Point2::new(9.0, 58.0),
        ];
        let h = homography_from_4(&src, &dst).unwrap();
        for (s, d) in src.iter().zip(&dst) {
            let p = apply(&h, *s);
            assert!((p - d).norm() < 1e-9, "{p} vs {d}");
        }
    }

    #[test]
    fn collinear_points_are_a_degenerate_homography() {
        let line = [
            Point2::new(0.0, 0.0),
            Point2::new(1.0, 1.0),
            Point2::new(2.0, 2.0),
            Point2::new(3.0, 3.0),
        ];
        assert!(homography_from_4(&line, &line).is_err());
    }

    #[test]
    fn least_squares_fit_recovers_a_known_homography_from_a_whole_grid() {
        let g = grid();
        let truth = Matrix3::new(30.0, 2.0, 100.0, -1.5, 29.0, 50.0, 1e-4, -2e-4, 1.0);
        let src: Vec<_> = (0..g.vertex_count())
            .map(|i| g.vertex_position(i))
            .collect();
        let dst: Vec<_> = src.iter().map(|p| apply(&truth, *p)).collect();
        let h = fit_homography(&src, &dst).unwrap();
        for (s, d) in src.iter().zip(&dst) {
            assert!((apply(&h, *s) - d).norm() < 1e-6);
        }
    }

    #[test]
    fn cell_homography_sends_the_square_corners_to_the_cell_vertices() {
        let g = grid();
        let verts: Vec<_> = (0..g.vertex_count())
            .map(|i| {
                let p = g.vertex_position(i);
                Point2::new(40.0 + 31.0 * p.x + 0.5 * p.y, 25.0 + 30.0 * p.y)
            })
            .collect();
        let h = g.cell_to_image(&verts, 2, 3, 32).unwrap();
        let [tl, tr, br, bl] = g.cell_vertices(2, 3);
        assert!((apply(&h, Point2::new(-0.5, -0.5)) - verts[tl]).norm() < 1e-9);
        assert!((apply(&h, Point2::new(31.5, -0.5)) - verts[tr]).norm() < 1e-9);
        assert!((apply(&h, Point2::new(31.5, 31.5)) - verts[br]).norm() < 1e-9);
        assert!((apply(&h, Point2::new(-0.5, 31.5)) - verts[bl]).norm() < 1e-9);
    }

    #[test]
    fn subpatch_distance_is_zero_at_the_hole_and_four_in_the_corners() {
        let g = grid();
        assert_eq!(g.subpatch(3.5, 2.5).unwrap().r, 0);
        assert_eq!(g.subpatch(3.5, 2.7).unwrap().r, 1);
        let corner = g.subpatch(3.01, 2.99).unwrap();
        assert_eq!((corner.row, corner.col, corner.r), (2, 3, 4));
        assert!(g.subpatch(-0.1, 1.0).is_none());
        assert!(g.subpatch(12.0, 1.0).is_none());
        assert!(g.subpatch(f64::NAN, 1.0).is_none());
    }
}
