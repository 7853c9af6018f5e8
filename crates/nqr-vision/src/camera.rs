//! The camera (docs/dataset.md): OpenCV's pinhole model with lens distortion, or its
//! fisheye model, and sampling a raw image through a homography and the lens in one
//! interpolation.
//!
//! Every homography of the pipeline lives in undistorted pixel coordinates (the
//! pinhole image of camera matrix P), where a flat raft is exactly one homography. For
//! the pinhole model P is K and the undistorted image is the raw image's size. A
//! fisheye lens sees more than a pinhole image of the same K and size holds, so its
//! undistorted image keeps K's focal lengths (the raw image's resolution at its centre,
//! where a raft seen straight on is smallest) and grows until the midpoints of the raw
//! image's four edges fit, up to [`FISHEYE_MAX_GROWTH`]; a wider lens's focal lengths
//! shrink instead. Python's reference is `python-train/nqr_train/align.py` (`Lens`,
//! `warp_from_raw`).

use nalgebra::{Matrix3, Point2, Vector3};
use opencv::core::{self, Mat, Point2d, Point3d, Scalar, Size, TermCriteria, Vector};
use opencv::prelude::*;
use opencv::{calib3d, imgcodecs, imgproc};

use nqr_core::dataset::{CameraCalibration, FISHEYE};
use nqr_core::{Error, Result};

fn cv(e: opencv::Error) -> Error {
    Error::Geometry(format!("OpenCV: {e}"))
}

fn to_mat(m: &Matrix3<f64>) -> Result<Mat> {
    let rows: Vec<[f64; 3]> = m.row_iter().map(|r| [r[0], r[1], r[2]]).collect();
    Mat::from_slice_2d(&rows).map_err(cv)
}

fn criteria() -> Result<TermCriteria> {
    TermCriteria::new(core::TermCriteria_COUNT + core::TermCriteria_EPS, 30, 1e-9).map_err(cv)
}

/// A fisheye's undistorted image is at most this many times the raw image's width and
/// height (4x its pixels: the undistortion's and the box network's time).
pub const FISHEYE_MAX_GROWTH: f64 = 2.0;

/// A robot's camera: intrinsics and distortion, with the undistortion maps cached.
pub struct Lens {
    k: Mat,
    dist: Mat,
    fisheye: bool,
    /// The undistorted image's camera matrix (module comment).
    p: Mat,
    p_mat: Matrix3<f64>,
    p_inv: Matrix3<f64>,
    /// The raw image's size.
    pub width: i32,
    pub height: i32,
    /// The undistorted image's size (the raw image's for the pinhole model).
    pub und_width: i32,
    pub und_height: i32,
    maps: Option<(Mat, Mat)>,
}

impl Lens {
    pub fn new(cal: &CameraCalibration) -> Result<Self> {
        let k = Mat::from_slice_2d(&cal.k).map_err(cv)?;
        let dist = Mat::from_slice(&cal.dist)
            .map_err(cv)?
            .try_clone()
            .map_err(cv)?;
        let km = Matrix3::from_row_slice(&cal.k.concat());
        let fisheye = cal.model == FISHEYE;
        let mut lens = Self {
            p: k.try_clone().map_err(cv)?,
            k,
            dist,
            fisheye,
            p_mat: km,
            p_inv: Matrix3::identity(),
            width: cal.width as i32,
            height: cal.height as i32,
            und_width: cal.width as i32,
            und_height: cal.height as i32,
            maps: None,
        };
        if fisheye {
            let (pm, w, h) = lens.fisheye_canvas(&km)?;
            lens.p = to_mat(&pm)?;
            lens.p_mat = pm;
            (lens.und_width, lens.und_height) = (w, h);
        }
        lens.p_inv = lens
            .p_mat
            .try_inverse()
            .ok_or_else(|| Error::Geometry("camera matrix K is singular".into()))?;
        Ok(lens)
    }

    /// A fisheye's undistorted image (module comment): its camera matrix and size.
    fn fisheye_canvas(&self, km: &Matrix3<f64>) -> Result<(Matrix3<f64>, i32, i32)> {
        let (w, h) = (f64::from(self.width - 1), f64::from(self.height - 1));
        let c = Point2::new(km[(0, 2)], km[(1, 2)]);
        let mids = [
            Point2::new(0.0, c.y),
            Point2::new(w, c.y),
            Point2::new(c.x, 0.0),
            Point2::new(c.x, h),
        ];
        let und = self.undistort_points(&mids)?; // with P = K still
        for (m, u) in mids.iter().zip(&und) {
            let du = (u - c).norm();
            if !du.is_finite() || du > 1e5 {
                return Err(Error::Geometry(format!(
                    "the fisheye calibration does not see its own image edge at ({:.0}, {:.0}) in front of the camera",
                    m.x, m.y
                )));
            }
        }
        // How far the image reaches from c at K's focal lengths, at least the raw image's extent.
        let (left, right) = ((c.x - und[0].x).max(c.x), (und[1].x - c.x).max(w - c.x));
        let (top, bottom) = ((c.y - und[2].y).max(c.y), (und[3].y - c.y).max(h - c.y));
        let s = 1f64
            .min(FISHEYE_MAX_GROWTH * w / (left + right))
            .min(FISHEYE_MAX_GROWTH * h / (top + bottom));
        let (ox, oy) = ((s * left).ceil(), (s * top).ceil());
        let mut p = *km;
        p.fixed_view_mut::<2, 2>(0, 0).scale_mut(s); // the focal lengths (and skew)
        (p[(0, 2)], p[(1, 2)]) = (ox, oy);
        // At most FISHEYE_MAX_GROWTH times the raw size (the ceilings could add a pixel).
        let size = |o: f64, far: f64, raw: i32| {
            (o + (s * far).ceil() + 1.0).min((FISHEYE_MAX_GROWTH * f64::from(raw)).floor()) as i32
        };
        let (uw, uh) = (size(ox, right, self.width), size(oy, bottom, self.height));
        if uw.saturating_mul(uh) as usize > MAX_IMAGE_PIXELS {
            return Err(Error::Geometry(format!(
                "the fisheye's undistorted image would be {uw} x {uh} pixels, more than any camera image"
            )));
        }
        Ok((p, uw, uh))
    }

    /// Raw image pixels -> undistorted pixels (iterative, to 1e-9).
    pub fn undistort_points(&self, pts: &[Point2<f64>]) -> Result<Vec<Point2<f64>>> {
        if pts.is_empty() {
            return Ok(vec![]);
        }
        let src: Vector<Point2d> = pts.iter().map(|p| Point2d::new(p.x, p.y)).collect();
        let mut dst = Vector::<Point2d>::new();
        let none = core::no_array();
        if self.fisheye {
            calib3d::fisheye_undistort_points(
                &src,
                &mut dst,
                &self.k,
                &self.dist,
                &none,
                &self.p,
                criteria()?,
            )
        } else {
            calib3d::undistort_points_iter(
                &src,
                &mut dst,
                &self.k,
                &self.dist,
                &none,
                &self.p,
                criteria()?,
            )
        }
        .map_err(cv)?;
        Ok(dst.iter().map(|p| Point2::new(p.x, p.y)).collect())
    }

    /// Undistorted pixels -> raw image pixels (OpenCV's forward lens model).
    pub fn distort_points(&self, pts: &[Point2<f64>]) -> Result<Vec<Point2<f64>>> {
        if pts.is_empty() {
            return Ok(vec![]);
        }
        let rays: Vec<Vector3<f64>> = pts
            .iter()
            .map(|p| {
                let n = self.p_inv * Vector3::new(p.x, p.y, 1.0);
                n / n.z
            })
            .collect();
        let mut out = Vector::<Point2d>::new();
        if self.fisheye {
            let n: Vector<Point2d> = rays.iter().map(|r| Point2d::new(r.x, r.y)).collect();
            // No skew: OpenCV's fisheye undistortion and maps ignore K's, so this must too.
            calib3d::fisheye_distort_points(&n, &mut out, &self.k, &self.dist, 0.0).map_err(cv)?;
        } else {
            let obj: Vector<Point3d> = rays.iter().map(|r| Point3d::new(r.x, r.y, 1.0)).collect();
            let zero = Mat::from_slice(&[0.0f64; 3]).map_err(cv)?;
            calib3d::project_points_def(&obj, &zero, &zero, &self.k, &self.dist, &mut out)
                .map_err(cv)?;
        }
        Ok(out.iter().map(|p| Point2::new(p.x, p.y)).collect())
    }

    /// x and y maps (CV_32FC1) of the lens for a `size` output whose camera matrix is
    /// `new_camera`: OpenCV's undistortion maps of the calibration's model.
    fn maps(&self, new_camera: &Mat, size: Size) -> Result<(Mat, Mat)> {
        let (mut m1, mut m2) = (Mat::default(), Mat::default());
        let none = core::no_array();
        if self.fisheye {
            calib3d::fisheye_init_undistort_rectify_map(
                &self.k,
                &self.dist,
                &none,
                new_camera,
                size,
                core::CV_32FC1,
                &mut m1,
                &mut m2,
            )
        } else {
            calib3d::init_undistort_rectify_map(
                &self.k,
                &self.dist,
                &none,
                new_camera,
                size,
                core::CV_32FC1,
                &mut m1,
                &mut m2,
            )
        }
        .map_err(cv)?;
        Ok((m1, m2))
    }

    /// The undistorted (pinhole) image: camera matrix P, `und_width` x `und_height`.
    pub fn undistort(&mut self, img: &Mat) -> Result<Mat> {
        if self.maps.is_none() {
            let size = Size::new(self.und_width, self.und_height);
            self.maps = Some(self.maps(&self.p, size)?);
        }
        let (m1, m2) = self.maps.as_ref().expect("maps set above");
        let mut out = Mat::default();
        imgproc::remap(
            img,
            &mut out,
            m1,
            m2,
            imgproc::INTER_LINEAR,
            core::BORDER_REPLICATE,
            Scalar::default(),
        )
        .map_err(cv)?;
        Ok(out)
    }

    /// Raw-image positions (x map, y map, CV_32FC1) of lens(H p) for every pixel p of a
    /// `width` x `height` output. OpenCV's undistortion maps do this when their "new
    /// camera" is H⁻¹P: they take p to P⁻¹H p and apply the lens, vectorized, instead of
    /// projecting every pixel as a 3-D point (most of a warp's time before).
    pub fn raw_maps(&self, h: &Matrix3<f64>, width: i32, height: i32) -> Result<(Mat, Mat)> {
        let hinv = h
            .try_inverse()
            .ok_or_else(|| Error::Geometry("the warp's homography is singular".into()))?;
        self.maps(&to_mat(&(hinv * self.p_mat))?, Size::new(width, height))
    }

    /// Sample the raw image at lens(H p) for every pixel p of a `width` x `height` output.
    pub fn warp_from_raw(
        &self,
        img: &Mat,
        h: &Matrix3<f64>,
        width: i32,
        height: i32,
    ) -> Result<Mat> {
        let (mx, my) = self.raw_maps(h, width, height)?;
        let mut out = Mat::default();
        imgproc::remap(
            img,
            &mut out,
            &mx,
            &my,
            imgproc::INTER_LINEAR,
            core::BORDER_REPLICATE,
            Scalar::default(),
        )
        .map_err(cv)?;
        Ok(out)
    }
}

/// The largest image read (64 megapixels, 192 MB decoded): more than any camera here
/// takes, less than a decompression bomb asks for.
pub const MAX_IMAGE_PIXELS: usize = 64_000_000;

/// Read an 8-bit BGR image; a missing, truncated, oversized or non-image file is an
/// error naming it.
pub fn read_image(path: &std::path::Path) -> Result<Mat> {
    let bad = |m: String| Error::Image {
        path: path.to_path_buf(),
        message: m,
    };
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    if bytes.is_empty() {
        return Err(bad("empty file, not a readable image".into()));
    }
    // The header's size first: a small file can claim a picture too large to decode.
    let size = imagesize::blob_size(&bytes)
        .map_err(|e| bad(format!("not a readable image (no image header: {e})")))?;
    if size.width.saturating_mul(size.height) > MAX_IMAGE_PIXELS {
        return Err(bad(format!(
            "{}x{} pixels is larger than any camera image ({MAX_IMAGE_PIXELS} pixels at most); not decoded",
            size.width, size.height
        )));
    }
    let buf = Vector::<u8>::from_slice(&bytes);
    let img = imgcodecs::imdecode(&buf, imgcodecs::IMREAD_COLOR)
        .map_err(|e| bad(format!("cannot decode: {e}")))?;
    if img.empty() {
        return Err(bad(
            "not a readable image (empty, corrupt or truncated?)".into()
        ));
    }
    Ok(img)
}

/// Write an image; the format follows the extension (PNG for exact pixels).
pub fn write_image(path: &std::path::Path, img: &Mat) -> Result<()> {
    let ok = imgcodecs::imwrite(path, img, &Vector::new()).map_err(cv)?;
    if !ok {
        return Err(Error::Dataset {
            path: path.to_path_buf(),
            message: "OpenCV could not write the image".into(),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lens() -> Lens {
        let cal = CameraCalibration {
            model: "opencv-pinhole".into(),
            width: 1280,
            height: 720,
            k: [[720.0, 0.0, 639.5], [0.0, 721.0, 359.5], [0.0, 0.0, 1.0]],
            dist: vec![-0.3, 0.08, 2e-4, -1e-4, 0.0],
        };
        Lens::new(&cal).unwrap()
    }

    /// A fisheye of K = [f 0 641; 0 f+1 358] over 1280 x 720 with some more barrel.
    fn fisheye_at(f: f64) -> Lens {
        let cal = CameraCalibration {
            model: FISHEYE.into(),
            width: 1280,
            height: 720,
            k: [[f, 0.0, 641.0], [0.0, f + 1.0, 358.0], [0.0, 0.0, 1.0]],
            dist: vec![-0.02, 0.004, -0.001, 0.0],
        };
        Lens::new(&cal).unwrap()
    }

    /// A wide lens: 1280 px across at f = 560 is about 130 degrees, the corners 74
    /// degrees off the axis.
    fn fisheye() -> Lens {
        fisheye_at(560.0)
    }

    /// Where the raw image's edge midpoints land, and how close the nearest comes to the
    /// undistorted image's border (negative: outside).
    fn edge_margin(l: &Lens) -> f64 {
        let mids = [
            Point2::new(0.0, 358.0),
            Point2::new(1279.0, 358.0),
            Point2::new(641.0, 0.0),
            Point2::new(641.0, 719.0),
        ];
        let und = l.undistort_points(&mids).unwrap();
        let back = l.distort_points(&und).unwrap();
        for (a, b) in mids.iter().zip(&back) {
            assert!((a - b).norm() < 1e-3, "{a} vs {b}");
        }
        let (w, h) = (f64::from(l.und_width - 1), f64::from(l.und_height - 1));
        und.iter()
            .map(|p| (p.x.min(w - p.x)).min(p.y.min(h - p.y)))
            .fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn a_fisheye_s_undistorted_image_keeps_k_s_focal_lengths_and_grows_to_hold_the_edges() {
        // About 90 degrees across: K's focal lengths, a larger image, every edge inside.
        let l = fisheye_at(800.0);
        assert_eq!(
            l.p_mat.fixed_view::<2, 2>(0, 0),
            l_k(&l).fixed_view::<2, 2>(0, 0)
        );
        assert!(
            l.und_width > 1280 + 200 && l.und_height > 720,
            "{} x {}",
            l.und_width,
            l.und_height
        );
        let m = edge_margin(&l);
        assert!((-0.5..1.5).contains(&m), "{m}"); // no larger than the edges need
        // About 130 degrees: the image stops at twice the raw width, the focal lengths shrink.
        let l = fisheye();
        let s = l.p_mat[(0, 0)] / 560.0;
        assert!(s < 1.0 && s > 0.8, "{s}");
        assert!(l.und_width <= 2 * 1280 && l.und_height <= 2 * 720);
        let m = edge_margin(&l);
        assert!((-0.5..1.5).contains(&m), "{m}");
    }

    fn l_k(l: &Lens) -> Matrix3<f64> {
        let v: Vec<f64> = l.k.data_typed::<f64>().unwrap().to_vec();
        Matrix3::from_row_slice(&v)
    }

    #[test]
    fn a_pinhole_s_undistorted_image_keeps_k() {
        let l = lens();
        let k = Matrix3::new(720.0, 0.0, 639.5, 0.0, 721.0, 359.5, 0.0, 0.0, 1.0);
        assert_eq!(l.p_mat, k);
        assert_eq!((l.und_width, l.und_height), (1280, 720));
    }

    #[test]
    fn unreadable_images_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("broken.jpg");
        std::fs::write(&p, b"\xff\xd8\xff not really a jpeg").unwrap();
        let e = read_image(&p).unwrap_err().to_string();
        assert!(e.contains("broken.jpg"), "{e}");
        let e = read_image(&dir.path().join("missing.png"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing.png"), "{e}");
    }

    #[test]
    fn distortion_round_trips() {
        for l in [lens(), fisheye()] {
            let raw = vec![
                Point2::new(12.0, 30.0),
                Point2::new(640.0, 360.0),
                Point2::new(1200.5, 700.25),
            ];
            let back = l
                .distort_points(&l.undistort_points(&raw).unwrap())
                .unwrap();
            for (a, b) in raw.iter().zip(&back) {
                assert!((a - b).norm() < 1e-3, "fisheye {}: {a} vs {b}", l.fisheye);
            }
        }
    }

    #[test]
    fn warp_maps_are_the_lens_of_the_homography() {
        for l in [lens(), fisheye()] {
            maps_follow_the_lens(&l);
        }
    }

    fn maps_follow_the_lens(l: &Lens) {
        let h = Matrix3::new(2.1, 0.3, 150.0, -0.2, 1.9, 80.0, 1e-4, -2e-4, 1.0);
        let (w, ht) = (320, 200);
        let (mx, my) = l.raw_maps(&h, w, ht).unwrap();
        let (sx, sy) = (
            mx.data_typed::<f32>().unwrap(),
            my.data_typed::<f32>().unwrap(),
        );
        let mut worst = 0.0f64;
        for (x, y) in [
            (0, 0),
            (319, 0),
            (0, 199),
            (319, 199),
            (160, 100),
            (17, 133),
        ] {
            let q = h * Vector3::new(f64::from(x), f64::from(y), 1.0);
            let want = l
                .distort_points(&[Point2::new(q.x / q.z, q.y / q.z)])
                .unwrap()[0];
            let i = (y * w + x) as usize;
            let got = Point2::new(f64::from(sx[i]), f64::from(sy[i]));
            worst = worst.max((got - want).norm());
        }
        assert!(worst < 1e-3, "{worst} px");
        let singular = Matrix3::new(1.0, 2.0, 3.0, 2.0, 4.0, 6.0, 0.0, 0.0, 1.0);
        assert!(l.raw_maps(&singular, 8, 8).is_err());
    }

    #[test]
    fn identity_warp_reproduces_an_undistorted_image_without_distortion() {
        let cal = CameraCalibration {
            model: "opencv-pinhole".into(),
            width: 64,
            height: 48,
            k: [[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]],
            dist: vec![0.0; 5],
        };
        let l = Lens::new(&cal).unwrap();
        let mut img =
            Mat::new_rows_cols_with_default(48, 64, core::CV_8UC1, Scalar::all(0.0)).unwrap();
        for (i, v) in img.data_bytes_mut().unwrap().iter_mut().enumerate() {
            *v = (i * 7 % 251) as u8;
        }
        let out = l.warp_from_raw(&img, &Matrix3::identity(), 64, 48).unwrap();
        assert_eq!(out.data_bytes().unwrap(), img.data_bytes().unwrap());
    }
}
