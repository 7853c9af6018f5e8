"""Cameras with OpenCV lens distortion looking at a plane (conveyor or bench): the
pinhole model, or the fisheye model for wide lenses close to the bench.

The plane is z = 0 in world coordinates, lengths in cell widths, y pointing down the
image. A camera is fixed per robot, so the remap from its image to a plane canvas is
computed once and reused for every capture. Labels are projected with
`cv2.projectPoints` (`cv2.fisheye.projectPoints`), the exact model that OpenCV's
undistortion inverts, so a pipeline that undistorts with the published calibration
sees a true pinhole image.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Camera:
    width: int
    height: int
    K: np.ndarray  # 3x3 intrinsics
    dist: np.ndarray  # k1, k2, p1, p2, k3 (OpenCV order); fisheye: k1, k2, k3, k4
    rvec: np.ndarray  # world -> camera rotation (Rodrigues)
    tvec: np.ndarray  # world -> camera translation
    fisheye: bool = False

    def calibration(self) -> dict:
        """What a robot knows about its camera: intrinsics and distortion (docs/dataset.md)."""
        return {
            "model": "opencv-fisheye" if self.fisheye else "opencv-pinhole",
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
        }

    def project(self, pts_xy: np.ndarray) -> np.ndarray:
        """Plane points [N x 2] -> distorted image pixels [N x 2]."""
        pts = np.concatenate([pts_xy, np.zeros((len(pts_xy), 1))], axis=1).astype(np.float64)
        if self.fisheye:
            img, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), self.rvec, self.tvec, self.K, self.dist)
            return img.reshape(-1, 2)
        img, _ = cv2.projectPoints(pts, self.rvec, self.tvec, self.K, self.dist)
        return img.reshape(-1, 2)

    def plane_lookup(self) -> tuple[np.ndarray, np.ndarray]:
        """For every image pixel, the plane point it sees: X, Y arrays [H x W] (float32)."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        pix = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9)
        if self.fisheye:
            norm = cv2.fisheye.undistortPoints(pix, self.K, self.dist, None, None, None, crit).reshape(-1, 2)
        else:
            norm = cv2.undistortPoints(pix, self.K, self.dist, None, None, None, crit).reshape(-1, 2)
        rays = np.concatenate([norm, np.ones((len(norm), 1))], axis=1)
        R, _ = cv2.Rodrigues(self.rvec)
        t = self.tvec.reshape(3)
        n = R[:, 2]  # plane normal in camera coordinates
        s = (n @ t) / (rays @ n)
        world = (rays * s[:, None] - t) @ R  # R^T (P - t)
        X = world[:, 0].reshape(self.height, self.width).astype(np.float32)
        Y = world[:, 1].reshape(self.height, self.width).astype(np.float32)
        return X, Y


def make_camera(
    rng: np.random.Generator,
    size: tuple[int, int],
    ppc: float,
    k1_range: tuple[float, float],
    tilt_deg: float,
    height_cells: float = 30.0,
    fisheye: bool = False,
) -> Camera:
    """A camera centred over the plane origin, `ppc` pixels per cell at the image centre.

    A fisheye camera sees at least the stretch of the plane that pinhole camera would,
    from closer: its half width 50-62 degrees off the axis (100-124 degrees across), so
    it has more pixels per cell at the centre and fewer at the edges."""
    w, h = size
    f = ppc * height_cells
    cx = w / 2 - 0.5 + rng.normal(0, w * 0.01)
    cy = h / 2 - 0.5 + rng.normal(0, h * 0.01)
    K = np.array([[f, 0, cx], [0, f * (1 + rng.normal(0, 0.002)), cy], [0, 0, 1]])
    # Radial coefficients are given for a normalized radius of 1 at the image half-width.
    scale = (w / 2 / f) ** 2
    k1 = rng.uniform(min(k1_range), max(k1_range)) / scale if any(k1_range) else 0.0
    p = rng.normal(0, 2e-4, 2) if k1 else np.zeros(2)
    dist = np.array([k1, 0.0, p[0], p[1], 0.0])
    tilt = np.deg2rad(tilt_deg)
    rvec = np.array([rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt), rng.normal(0, 0.005)])
    # The plane origin lies on the optical axis, `height_cells` in front of the camera.
    tvec = np.array([0.0, 0.0, height_cells])
    if not fisheye:
        return Camera(w, h, K, dist, rvec, tvec)
    # Drawn after everything a pinhole camera draws, which stays as it was.
    half = np.deg2rad(rng.uniform(50, 62))
    f_fish = w / 2 / half
    # As close as it can be while it still sees the plane's half width and half height
    # the pinhole camera sees (θ = r / f for an equidistant lens).
    tvec = np.array([0.0, 0.0, max(r / f * height_cells / np.tan(r / f_fish) for r in (w / 2, h / 2))])
    K = K.copy()
    K[:2, :2] *= f_fish / f
    dist = np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.005, 0.005), 0.0, 0.0])
    return Camera(w, h, K, dist, rvec, tvec, fisheye=True)


@dataclass
class Canvas:
    """A raster of a plane region: pixel (j, i) holds the plane point (x0 + j / ppc, y0 + i / ppc)."""

    x0: float
    y0: float
    ppc: float
    width: int
    height: int

    def maps_for(self, X: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return ((X - self.x0) * self.ppc).astype(np.float32), ((Y - self.y0) * self.ppc).astype(np.float32)


def photograph(canvas_img: np.ndarray, maps: tuple[np.ndarray, np.ndarray], background: tuple) -> np.ndarray:
    """Render the camera image from a canvas of the plane through precomputed maps."""
    return cv2.remap(
        canvas_img, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=background
    )


def vignette(width: int, height: int, strength: float, rng: np.random.Generator) -> np.ndarray:
    """Multiplicative radial falloff [H x W x 1], 1 at the (slightly offset) centre."""
    cx = width / 2 + rng.normal(0, width * 0.03)
    cy = height / 2 + rng.normal(0, height * 0.03)
    xs = (np.arange(width, dtype=np.float32) - cx) / (width / 2)
    ys = (np.arange(height, dtype=np.float32) - cy) / (width / 2)
    r2 = xs[None, :] ** 2 + ys[:, None] ** 2
    return (1.0 - strength * np.clip(r2, 0, 2) / 1.6)[..., None].astype(np.float32)
