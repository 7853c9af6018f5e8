//! The camera (docs/dataset.md): OpenCV's pinhole model with lens distortion, and
//! sampling a raw image through a homography and the lens in one interpolation.
//!
//! Every homography of the pipeline lives in undistorted pixel coordinates (the
//! pinhole image, same K), where a flat raft is exactly one homography. Python's
//! reference is `python-train/nqr_train/align.py` (`Lens`, `warp_from_raw`).

use nalgebra::{Matrix3, Point2, Vector3};
use opencv::core::{self, Mat, Point2d, Point3d, Scalar, Size, TermCriteria, Vector};
use opencv::prelude::*;
use opencv::{calib3d, imgcodecs, imgproc};

use nqr_core::dataset::CameraCalibration;
use nqr_core::{Error, Result};

fn cv(e: opencv::Error) -> Error {
    Error::Geometry(format!("OpenCV: {e}"))
}

/// A robot's camera: intrinsics and distortion, with the undistortion maps cached.
pub struct Lens {
    k: Mat,
    dist: Mat,
    k_mat: Matrix3<f64>,
    k_inv: Matrix3<f64>,
    pub width: i32,
    pub height: i32,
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
        let k_inv = km
            .try_inverse()
            .ok_or_else(|| Error::Geometry("camera matrix K is singular".into()))?;
        Ok(Self {
            k,
            dist,
            k_mat: km,
            k_inv,
            width: cal.width as i32,
            height: cal.height as i32,
            maps: None,
        })
    }

    /// Raw image pixels -> undistorted pixels (iterative, to 1e-9).
    pub fn undistort_points(&self, pts: &[Point2<f64>]) -> Result<Vec<Point2<f64>>> {
        if pts.is_empty() {
            return Ok(vec![]);
        }
        let src: Vector<Point2d> = pts.iter().map(|p| Point2d::new(p.x, p.y)).collect();
        let mut dst = Vector::<Point2d>::new();
        let crit = TermCriteria::new(core::TermCriteria_COUNT + core::TermCriteria_EPS, 30, 1e-9)
            .map_err(cv)?;
        calib3d::undistort_points_iter(
            &src,
            &mut dst,
            &self.k,
            &self.dist,
            &core::no_array(),
            &self.k,
            crit,
        )
        .map_err(cv)?;
        Ok(dst.iter().map(|p| Point2::new(p.x, p.y)).collect())
    }

    /// Undistorted pixels -> raw image pixels (OpenCV's forward lens model).
    pub fn distort_points(&self, pts: &[Point2<f64>]) -> Result<Vec<Point2<f64>>> {
        if pts.is_empty() {
            return Ok(vec![]);
        }
        let obj: Vector<Point3d> = pts
            .iter()
            .map(|p| {
                let n = self.k_inv * Vector3::new(p.x, p.y, 1.0);
                Point3d::new(n.x / n.z, n.y / n.z, 1.0)
            })
            .collect();
        let zero = Mat::from_slice(&[0.0f64; 3]).map_err(cv)?;
        let mut out = Vector::<Point2d>::new();
        calib3d::project_points_def(&obj, &zero, &zero, &self.k, &self.dist, &mut out)
            .map_err(cv)?;
        Ok(out.iter().map(|p| Point2::new(p.x, p.y)).collect())
    }

    /// The undistorted (pinhole) image, same size and K.
    pub fn undistort(&mut self, img: &Mat) -> Result<Mat> {
        if self.maps.is_none() {
            let (mut m1, mut m2) = (Mat::default(), Mat::default());
            calib3d::init_undistort_rectify_map(
                &self.k,
                &self.dist,
                &core::no_array(),
                &self.k,
                Size::new(self.width, self.height),
                core::CV_32FC1,
                &mut m1,
                &mut m2,
            )
            .map_err(cv)?;
            self.maps = Some((m1, m2));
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
    /// camera" is H⁻¹K: they take p to K⁻¹H p and apply the lens, vectorized, instead of
    /// projecting every pixel as a 3-D point (most of a warp's time before).
    pub fn raw_maps(&self, h: &Matrix3<f64>, width: i32, height: i32) -> Result<(Mat, Mat)> {
        let hinv = h
            .try_inverse()
            .ok_or_else(|| Error::Geometry("the warp's homography is singular".into()))?;
        let ar = hinv * self.k_mat;
        let rows: Vec<[f64; 3]> = ar.row_iter().map(|r| [r[0], r[1], r[2]]).collect();
        let ar = Mat::from_slice_2d(&rows).map_err(cv)?;
        let (mut mx, mut my) = (Mat::default(), Mat::default());
        calib3d::init_undistort_rectify_map(
            &self.k,
            &self.dist,
            &core::no_array(),
            &ar,
            Size::new(width, height),
            core::CV_32FC1,
            &mut mx,
            &mut my,
        )
        .map_err(cv)?;
        Ok((mx, my))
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
        let l = lens();
        let raw = vec![
            Point2::new(12.0, 30.0),
            Point2::new(640.0, 360.0),
            Point2::new(1200.5, 700.25),
        ];
        let back = l
            .distort_points(&l.undistort_points(&raw).unwrap())
            .unwrap();
        for (a, b) in raw.iter().zip(&back) {
            assert!((a - b).norm() < 1e-3, "{a} vs {b}");
        }
    }

    #[test]
    fn warp_maps_are_the_lens_of_the_homography() {
        let l = lens();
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
