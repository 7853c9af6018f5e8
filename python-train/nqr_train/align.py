"""Alignment (paper §III-B): from a raw camera image to normalized raft images.

This is the reference implementation that `nqr_core` (Rust) reproduces.

1. **BBox NN** on the undistorted image, downscaled by `box_scale`: heatmaps of the
   four raft corners by image position (top-left, top-right, bottom-right,
   bottom-left), grouped into rafts geometrically (`group_corners`; a centre
   heatmap was tried first and failed: the raft centre is too far from anything
   the network can see). A raft's corners are then put in raft order (landscape:
   the top-left is the origin; portrait: the top-right, so the raft frame keeps its
   handedness); which of the two 180° readings a grower sees is unknown, and the
   matcher compares both.
2. **Crop**: the raft frame [-1, cols+1] x [-1, rows+1] is warped to `crop_ppc`
   pixels per cell through the corners' homography.
3. **Vertex NN** on the crop: one heatmap of grid vertices with sub-pixel offsets.
   Each peak is assigned to the nearest grid vertex of the crop's raft frame, and a
   homography is fitted with RANSAC (missing and spurious peaks are normal), then
   refitted by least squares on the inliers. A raft whose fit has too few inliers is
   rejected with a reason.
4. **Normalize**: every output pixel is mapped through the fitted homography and
   the lens model straight into the *raw* image (one interpolation, no separate
   undistortion pass), `cell_px` pixels per cell.

All homographies live in undistorted pixel coordinates (the pinhole image of camera
matrix P), where a flat raft is exactly one homography. P is K for OpenCV's pinhole
model, and the undistorted image is the raw image's size. A fisheye sees more than a
pinhole image of K and that size holds: its undistorted image keeps K's focal lengths
and grows until the raw image's edge midpoints fit, up to FISHEYE_MAX_GROWTH times the
raw width and height; a wider lens's focal lengths shrink instead (as nqr_vision).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import cv2
import numpy as np

from .models.keypoints import STRIDE

CRIT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-9)


# ---- camera -----------------------------------------------------------------------------------------------


PINHOLE, FISHEYE = "opencv-pinhole", "opencv-fisheye"  # the lens models a calibration may name (docs/dataset.md)
FISHEYE_MAX_GROWTH = 2.0  # a fisheye's undistorted image, at most this times the raw width and height


@dataclass
class Lens:
    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int
    fisheye: bool = False
    P: np.ndarray = field(default=None, repr=False)  # the undistorted image's camera matrix
    und_size: tuple[int, int] = field(default=None, repr=False)  # its (width, height)
    _maps: tuple | None = field(default=None, repr=False)

    def __post_init__(self):
        self.P, self.und_size = self.K.copy(), (self.width, self.height)
        if self.fisheye:
            self.P, self.und_size = self._fisheye_canvas()

    @classmethod
    def from_calibration(cls, cal: dict) -> Lens:
        if cal.get("model") not in (PINHOLE, FISHEYE):
            raise ValueError(f"camera model {cal.get('model')!r} is not supported "
                             f"(expected {PINHOLE!r} or {FISHEYE!r})")  # fmt: skip
        K, w, h = np.array(cal["K"], np.float64), int(cal["width"]), int(cal["height"])
        if not (0 <= K[0, 2] <= w - 1 and 0 <= K[1, 2] <= h - 1):
            raise ValueError(f"K's principal point ({K[0, 2]}, {K[1, 2]}) lies outside the {w} x {h} image")
        return cls(K, np.array(cal["dist"], np.float64), w, h, cal["model"] == FISHEYE)

    def _fisheye_canvas(self) -> tuple[np.ndarray, tuple[int, int]]:
        """A fisheye's undistorted image (module docstring): P and its size, as nqr_vision."""
        c = self.K[:2, 2]
        w, h = self.width - 1, self.height - 1
        mids = np.array([[0, c[1]], [w, c[1]], [c[0], 0], [c[0], h]], np.float64)
        und = self.undistort_points(mids)  # with P = K still
        if not np.all(np.isfinite(und).all(1) & (np.linalg.norm(und - c, axis=1) <= 1e5)):
            raise ValueError("the fisheye calibration does not see its own image edges in front of the camera")
        # How far the image reaches from c at K's focal lengths, at least the raw image's extent.
        left, right = max(c[0] - und[0, 0], c[0]), max(und[1, 0] - c[0], w - c[0])
        top, bottom = max(c[1] - und[2, 1], c[1]), max(und[3, 1] - c[1], h - c[1])
        s = min(1.0, FISHEYE_MAX_GROWTH * w / (left + right), FISHEYE_MAX_GROWTH * h / (top + bottom))
        ox, oy = float(np.ceil(s * left)), float(np.ceil(s * top))
        P = self.K.copy()
        P[:2, :2] *= s  # the focal lengths (and skew)
        P[0, 2], P[1, 2] = ox, oy
        # At most FISHEYE_MAX_GROWTH times the raw size (the ceilings could add a pixel).
        size = [min(o + np.ceil(s * far) + 1, np.floor(FISHEYE_MAX_GROWTH * raw))
                for o, far, raw in ((ox, right, self.width), (oy, bottom, self.height))]  # fmt: skip
        return P, (int(size[0]), int(size[1]))

    def undistort_points(self, pts: np.ndarray) -> np.ndarray:
        """Raw image pixels [N x 2] -> undistorted (pinhole) pixels of camera matrix P."""
        p = np.asarray(pts, np.float64).reshape(-1, 1, 2)
        if self.fisheye:
            return cv2.fisheye.undistortPoints(p, self.K, self.dist, None, None, self.P, CRIT).reshape(-1, 2)
        return cv2.undistortPoints(p, self.K, self.dist, None, None, self.P, CRIT).reshape(-1, 2)

    def distort_points(self, pts: np.ndarray) -> np.ndarray:
        """Undistorted pixels [N x 2] -> raw image pixels (OpenCV's forward lens model)."""
        p = np.asarray(pts, np.float64).reshape(-1, 2)
        n = np.concatenate([p, np.ones((len(p), 1))], 1) @ np.linalg.inv(self.P).T
        n = n[:, :2] / n[:, 2:]
        if self.fisheye:  # no skew: OpenCV's fisheye undistortion and maps ignore K's
            return cv2.fisheye.distortPoints(n.reshape(-1, 1, 2), self.K, self.dist, alpha=0.0).reshape(-1, 2)
        obj = np.concatenate([n, np.ones((len(n), 1))], 1)
        out, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), self.K, self.dist)
        return out.reshape(-1, 2)

    def maps(self, new_camera: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """x and y maps (float32) of the lens for an output of camera matrix `new_camera`."""
        init = cv2.fisheye.initUndistortRectifyMap if self.fisheye else cv2.initUndistortRectifyMap
        return init(self.K, self.dist, None, new_camera, tuple(size), cv2.CV_32FC1)

    def undistort(self, img: np.ndarray) -> np.ndarray:
        if self._maps is None:
            self._maps = self.maps(self.P, self.und_size)
        return cv2.remap(img, self._maps[0], self._maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def lenses(farm) -> dict[str, Lens]:
    """Every robot's lens of a dataset (nqr_train.dataset.Farm), by robot name."""
    return {r["name"]: Lens.from_calibration(farm.camera(r["name"])) for r in farm.meta["robots"]}


def warp_from_raw(img: np.ndarray, lens: Lens, H_dst_to_undist: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Sample the raw image at lens(H @ p) for every pixel p of a (width, height) output."""
    mx, my = raw_maps(lens, H_dst_to_undist, size)
    return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def raw_maps(lens: Lens, H_dst_to_undist: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Raw-image x and y maps (float32) of lens(H @ p): OpenCV's undistortion maps with
    H^-1 P as the new camera take p to P^-1 H p and apply the lens (as nqr_vision's Lens::raw_maps)."""
    return lens.maps(np.linalg.inv(np.asarray(H_dst_to_undist, np.float64)) @ lens.P, size)


# ---- raft geometry ----------------------------------------------------------------------------------------


def outline(rows: int, cols: int, border: float) -> np.ndarray:
    """The raft's physical corners in the raft frame, in raft order (docs/dataset.md)."""
    b = border
    return np.array([[-b, -b], [cols + b, -b], [cols + b, rows + b], [-b, rows + b]], np.float64)


def grid_points(rows: int, cols: int) -> np.ndarray:
    r, c = np.mgrid[0 : rows + 1, 0 : cols + 1]
    return np.stack([c.ravel(), r.ravel()], 1).astype(np.float64)


def image_order(corners: np.ndarray) -> np.ndarray:
    """Four corners in any order -> top-left, top-right, bottom-right, bottom-left by image position."""
    c = np.asarray(corners, np.float64)
    s, d = c.sum(1), c[:, 0] - c[:, 1]
    return c[[np.argmin(s), np.argmax(d), np.argmax(s), np.argmin(d)]]


def raft_order(img_corners: np.ndarray) -> np.ndarray:
    """Image-ordered corners -> raft order: the long side is the raft's u axis (cols >= rows)."""
    tl, tr, br, bl = img_corners
    if np.linalg.norm(tr - tl) >= np.linalg.norm(bl - tl):
        return np.array([tl, tr, br, bl])
    return np.array([tr, br, bl, tl])


def apply_h(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    p = np.asarray(pts, np.float64).reshape(-1, 2)
    q = np.concatenate([p, np.ones((len(p), 1))], 1) @ H.T
    return q[:, :2] / q[:, 2:]


@dataclass(frozen=True)
class CropGeometry:
    """The vertex crop: raft frame [-margin, cols+margin] x [-margin, rows+margin] at `ppc` pixels per cell."""

    rows: int
    cols: int
    ppc: int
    margin: float = 1.0

    @property
    def size(self) -> tuple[int, int]:
        w = int(np.ceil((self.cols + 2 * self.margin) * self.ppc / 8) * 8)
        h = int(np.ceil((self.rows + 2 * self.margin) * self.ppc / 8) * 8)
        return w, h

    def crop_to_raft(self) -> np.ndarray:
        """Crop pixel centres -> raft frame (3x3)."""
        s = 1.0 / self.ppc
        return np.array([[s, 0, -self.margin + 0.5 * s], [0, s, -self.margin + 0.5 * s], [0, 0, 1]])


def normalized_to_raft(cell_px: int) -> np.ndarray:
    """Normalized raft pixel centres -> raft frame: cell corners sit at -0.5 and cell_px - 0.5."""
    s = 1.0 / cell_px
    return np.array([[s, 0, 0.5 * s], [0, s, 0.5 * s], [0, 0, 1]])


def fit_grid(points_uv: np.ndarray, points_img: np.ndarray) -> np.ndarray:
    """Least-squares homography raft frame -> undistorted image."""
    H, _ = cv2.findHomography(points_uv.astype(np.float64), points_img.astype(np.float64), 0)
    if H is None:
        raise ValueError("degenerate grid")
    return H


def normalize(img: np.ndarray, lens: Lens, H_raft: np.ndarray, rows: int, cols: int, cell_px: int) -> np.ndarray:
    """Raw image + raft homography (raft frame -> undistorted px) -> normalized raft image."""
    return warp_from_raw(img, lens, H_raft @ normalized_to_raft(cell_px), (cols * cell_px, rows * cell_px))


def raft_from_label_vertices(lens: Lens, vertices_raw: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """Ground-truth homography of a labelled raft (vertices in raw pixels, raft order)."""
    return fit_grid(grid_points(rows, cols), lens.undistort_points(vertices_raw))


# ---- heatmap targets and decoding --------------------------------------------------------------------------


def to_output(xy: np.ndarray) -> np.ndarray:
    """Network input pixel coordinates -> output pixel coordinates (pixel centres at integers)."""
    return (np.asarray(xy, np.float64) - 0.5 * (STRIDE - 1)) / STRIDE


def to_input(o: np.ndarray) -> np.ndarray:
    return np.asarray(o, np.float64) * STRIDE + 0.5 * (STRIDE - 1)


def render_targets(shape: tuple[int, int], channels: list[np.ndarray], sigma: float):
    """Keypoints per heatmap channel (output pixels) -> heat [C x h x w], offset [2 x h x w], mask [h x w].

    Each keypoint's nearest pixel is 1 (a positive), with a Gaussian around it; the
    offset target holds the keypoint's sub-pixel position at its positive pixel.
    """
    h, w = shape
    heat = np.zeros((len(channels), h, w), np.float32)
    off = np.zeros((2, h, w), np.float32)
    mask = np.zeros((h, w), np.float32)
    ys, xs = np.mgrid[0:h, 0:w]
    r = int(np.ceil(3 * sigma))
    for k, pts in enumerate(channels):
        for x, y in np.asarray(pts, np.float64).reshape(-1, 2):
            j, i = int(round(x)), int(round(y))
            if not (0 <= i < h and 0 <= j < w):
                continue
            i0, i1, j0, j1 = max(i - r, 0), min(i + r + 1, h), max(j - r, 0), min(j + r + 1, w)
            g = np.exp(-((xs[i0:i1, j0:j1] - x) ** 2 + (ys[i0:i1, j0:j1] - y) ** 2) / (2 * sigma**2))
            heat[k, i0:i1, j0:j1] = np.maximum(heat[k, i0:i1, j0:j1], g)
            heat[k, i, j] = 1.0
            off[:, i, j] = (x - j, y - i)
            mask[i, j] = 1.0
    return heat, off, mask


def peaks(score: np.ndarray, threshold: float) -> np.ndarray:
    """Local maxima (3x3) of a score map above threshold -> [N x 3] (row, col, score), best first."""
    dil = cv2.dilate(score.astype(np.float32), np.ones((3, 3), np.uint8))
    i, j = np.nonzero((score >= dil) & (score > threshold))
    s = score[i, j]
    order = np.argsort(-s, kind="stable")
    return np.stack([i[order], j[order], s[order]], 1)


def sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def decode(out: np.ndarray, channel: int, heatmaps: int, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """One heatmap channel of a network output [C x h x w] -> points [N x 3] (x, y, score) in input
    pixels, best first, and their output pixels [N x 2] (row, col)."""
    pk = peaks(sigmoid(out[channel]), threshold)
    i, j = pk[:, 0].astype(int), pk[:, 1].astype(int)
    o = np.stack([j + out[heatmaps, i, j], i + out[heatmaps + 1, i, j]], 1)
    return np.concatenate([to_input(o), pk[:, 2:]], 1), np.stack([i, j], 1)


# ---- the pipeline ---------------------------------------------------------------------------------------


@dataclass
class AlignConf:
    box_scale: int = 5
    box_threshold: float = 0.2  # 0.3 missed 2 of 45 rafts whose corner peaks were faint (docs/results.md)
    vertex_threshold: float = 0.3
    vertex_assign: float = 0.35  # cells: a peak farther from every grid vertex is spurious
    ransac_px: float = 0.08  # cells (scaled by the raft's size in the image)
    min_inliers: float = 0.5  # share of grid vertices
    fit_rounds: int = 3  # assign peaks, fit, reassign with the fit
    cell_px: int = 32


@dataclass
class RaftFit:
    corners: np.ndarray  # 4 x 2 raw image pixels, raft order (one of the two 180° readings)
    H: np.ndarray | None  # raft frame -> undistorted px; None when rejected
    vertices: np.ndarray | None  # all grid vertices, raw pixels
    inliers: int
    detected: int
    score: float
    reason: str = ""  # why it was rejected (empty when accepted)
    peaks: dict | None = None  # the Vertex NN's own vertices: (col, row) -> raw pixel, before the fit

    @property
    def ok(self) -> bool:
        return self.H is not None


# A network is any callable: float32 [1 x H x W x 3] BGR 0..255 -> [1 x C x H/2 x W/2] (torch or ONNX Runtime).
BOX_HEATMAPS = 4  # corner heatmaps by image position: TL, TR, BR, BL


def box_input_size(width: int, height: int, scale: int) -> tuple[int, int]:
    return max(8, int(round(width / scale / 8)) * 8), max(8, int(round(height / scale / 8)) * 8)


def box_input(und: np.ndarray, scale: int) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted image -> box-net input and the 3x3 map from its pixels to undistorted pixels."""
    h, w = und.shape[:2]
    iw, ih = box_input_size(w, h, scale)
    sx, sy = w / iw, h / ih
    A = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]])
    return cv2.resize(und, (iw, ih), interpolation=cv2.INTER_AREA), A


# Corner peaks at least this sure group first, among themselves: weaker peaks inside a raft
# (the junctions of dark cell walls look like a rim's corner) then neither block its sides
# nor stand in for its far corners.
STRONG_PEAK = 0.5
# A seeding image's raft: the largest quadrilateral of the best ONE_RAFT_PEAKS corner peaks of
# each type, down to ONE_RAFT_THRESHOLD (below the box threshold: one faint rim corner must not
# lose the raft).
ONE_RAFT_PEAKS = 6
ONE_RAFT_THRESHOLD = 0.1


def group_corners(
    corners: list[np.ndarray], aspect: float, aspect_tol: float = 1.35, max_side: float = np.inf,
    size: tuple[float, float] | None = None, strong: float = STRONG_PEAK,
) -> list[tuple[np.ndarray, float]]:  # fmt: skip
    """Corner peaks by type (TL, TR, BR, BL; each [N x 3] x, y, score) -> rafts [(4 x 2 image-ordered, score)].

    A raft's corners are of four different types, so grouping is geometric: from a
    top-left corner, its top-right is the nearest one to the right on about the same
    row, its bottom-left the nearest one below, its bottom-right the one nearest to
    the parallelogram's fourth corner. A side must be clear: a corner inside it
    belongs to a raft in between. Rafts may touch on a bench, and then two corners
    share a spot and one is often missed, so every corner type takes a turn as the
    start (with its two neighbours along the sides), groups with all four corners
    seen claim their corners first, and then a missing fourth corner is completed
    as a parallelogram. A group must have the raft's aspect ratio (either way
    round) within `aspect_tol`, and no side longer than `max_side`. Given the typical
    (long, short) side of the image's rafts, `size`, a raft of which only one side's
    two corners were seen is completed with the other side's length. With `strong` > 0
    the four- and three-corner steps run first with the peaks of at least `strong` alone
    (for starts, sides and clearance; a fourth corner may be any peak), then with every
    peak left.
    """
    used = [np.zeros(len(c), bool) for c in corners]
    every_all = np.concatenate([c for c in corners if len(c)]) if any(len(c) for c in corners) else np.zeros((0, 3))
    floor = 0.0

    def clear(p: np.ndarray, q: np.ndarray) -> bool:
        """No other corner lies inside the side p -> q (it would belong to a raft in between)."""
        every = every_all[every_all[:, 2] >= floor, :2]
        if not len(every):
            return True
        d = q - p
        length = np.linalg.norm(d)
        t = (every - p) @ d / length**2
        off = np.abs((every - p) @ np.array([-d[1], d[0]])) / length
        return not ((t > 0.15) & (t < 0.85) & (off < 0.15 * length)).any()

    def nearest(k: int, origin: np.ndarray, along: np.ndarray) -> int | None:
        """Unused peak of type k in direction `along` from origin (within 20°), nearest, on a clear side."""
        p = corners[k]
        if not len(p):
            return None
        d = p[:, :2] - origin
        t = d @ along
        off = np.abs(d @ np.array([-along[1], along[0]]))
        ok = (~used[k]) & (p[:, 2] >= floor) & (t > 4) & (t <= max_side) & (off < 0.36 * t)
        if not ok.any():
            return None
        n = int(np.flatnonzero(ok)[np.argmin(t[ok])])
        return n if clear(origin, p[n, :2]) else None

    rafts = []
    starts = (  # start type, its neighbour along the row and its direction, along the column, the opposite
        (0, 1, (1, 0), 3, (0, 1), 2),  # TL: TR to the right, BL below, BR opposite
        (1, 0, (-1, 0), 2, (0, 1), 3),  # TR: TL to the left, BR below
        (2, 3, (-1, 0), 1, (0, -1), 0),  # BR: BL to the left, TR above
        (3, 2, (1, 0), 0, (0, -1), 1),  # BL: BR to the right, TL above
    )
    tiers = ((strong, True), (strong, False)) if strong > 0 else ()
    for floor, need_fourth in (*tiers, (0.0, True), (0.0, False)):
        # Rafts with all four corners seen claim their corners first, sure corners before faint ones.
        for start, a, sa, b, sb, c_ in starts:
            for n in np.argsort(-corners[start][:, 2]) if len(corners[start]) else []:
                if used[start][n] or corners[start][n, 2] < floor:
                    continue
                o = corners[start][n, :2]
                i, j = nearest(a, o, np.array(sa, float)), nearest(b, o, np.array(sb, float))
                if i is None or j is None:
                    continue
                pa, pb = corners[a][i, :2], corners[b][j, :2]
                guess = pa + pb - o
                quad = {start: o, a: pa, b: pb, c_: guess}
                scores = [corners[start][n, 2], corners[a][i, 2], corners[b][j, 2]]
                pc = corners[c_]
                m = None
                if len(pc):
                    dist = np.linalg.norm(pc[:, :2] - guess, axis=1)
                    dist[used[c_]] = np.inf
                    m = int(np.argmin(dist))
                    if dist[m] <= 0.25 * min(np.linalg.norm(pa - o), np.linalg.norm(pb - o)):
                        quad[c_] = pc[m, :2]
                        scores.append(pc[m, 2])
                    else:
                        m = None
                if need_fourth and m is None:
                    continue
                q = np.array([quad[0], quad[1], quad[2], quad[3]])
                w = (np.linalg.norm(q[1] - q[0]) + np.linalg.norm(q[2] - q[3])) / 2
                h = (np.linalg.norm(q[3] - q[0]) + np.linalg.norm(q[2] - q[1])) / 2
                r = max(w, h) / max(min(w, h), 1e-6)
                if not (aspect / aspect_tol <= r <= aspect * aspect_tol):
                    continue
                used[start][n], used[a][i], used[b][j] = True, True, True
                if m is not None:
                    used[c_][m] = True
                rafts.append((q, float(np.mean(scores)) * len(scores) / 4))
    floor = 0.0
    if size is not None:
        long, short = size
        sides = (  # first corner, second, direction along the side, toward the raft, the other two (from 1st, 2nd)
            (0, 1, (1, 0), (0, 1), 3, 2),  # top side: TL -> TR, raft below
            (3, 2, (1, 0), (0, -1), 0, 1),  # bottom side: BL -> BR, raft above
            (0, 3, (0, 1), (1, 0), 1, 2),  # left side: TL -> BL, raft to the right
            (1, 2, (0, 1), (-1, 0), 0, 3),  # right side: TR -> BR, raft to the left
        )
        for a, b, along, inward, oa, ob in sides:
            for n in np.argsort(-corners[a][:, 2]) if len(corners[a]) else []:
                if used[a][n]:
                    continue
                o = corners[a][n, :2]
                j = nearest(b, o, np.array(along, float))
                if j is None:
                    continue
                d = corners[b][j, :2] - o
                length = np.linalg.norm(d)
                if abs(length / short - 1) <= 0.15:
                    other = long
                elif abs(length / long - 1) <= 0.15:
                    other = short
                else:
                    continue
                normal = np.array([-d[1], d[0]]) / length
                normal = normal if normal @ np.array(inward, float) > 0 else -normal
                quad = {a: o, b: corners[b][j, :2], oa: o + other * normal, ob: corners[b][j, :2] + other * normal}
                used[a][n], used[b][j] = True, True
                score = (corners[a][n, 2] + corners[b][j, 2]) / 4
                rafts.append((np.array([quad[0], quad[1], quad[2], quad[3]]), float(score)))
    return sorted(rafts, key=lambda x: -x[1])


def group_rafts(peaks_by_type: list[np.ndarray], aspect: float) -> list[tuple[np.ndarray, float]]:
    """One image's corner peaks -> its rafts, as the robots group them (nqr_vision::align::detect)."""
    groups = group_corners(peaks_by_type, aspect, strong=0.0)
    if len(groups) < 3:
        return group_corners(peaks_by_type, aspect)
    # Rafts of one image are about the same size: a group spanning two rafts (whose shared
    # corners were missed) is too long. Regroup with sides at most 1.2 x the median, which
    # comes from grouping without STRONG_PEAK: rafts touch on a bench, and a raft whose shared
    # corner is faint would take its neighbour's sure one.
    sides = np.array([sorted([np.linalg.norm(q[1] - q[0]), np.linalg.norm(q[3] - q[0])]) for q, _ in groups])
    short, long = np.median(sides, axis=0)
    return group_corners(peaks_by_type, aspect, max_side=1.2 * long, size=(long, short))


def largest_raft(
    peaks_by_type: list[np.ndarray], aspect: float, aspect_tol: float = 1.35, k: int = ONE_RAFT_PEAKS
) -> tuple[np.ndarray, float] | None:  # fmt: skip
    """The largest quadrilateral of one peak of each type among the `k` best of each: the raft
    of an image that holds one (a seeding image), or None. Its corners must lie in image order
    (TL left of TR, above BL, ...), opposite sides within `aspect_tol` of each other and the
    shape within `aspect_tol` of the raft's aspect, either way round.

    Dark cell walls meet like a raft's corners, so the box network also fires inside the raft;
    those junctions can only span a smaller quadrilateral than the rim's corners."""
    tops = [np.asarray(p, np.float64).reshape(-1, 3)[:k] for p in peaks_by_type]
    if any(len(p) == 0 for p in tops):
        return None
    best, best_area = None, 0.0
    for a, b, c, d in itertools.product(*tops):  # TL, TR, BR, BL
        q = np.array([a[:2], b[:2], c[:2], d[:2]])
        if not (q[1, 0] > q[0, 0] and q[2, 0] > q[3, 0] and q[3, 1] > q[0, 1] and q[2, 1] > q[1, 1]):
            continue
        top, right = np.linalg.norm(q[1] - q[0]), np.linalg.norm(q[2] - q[1])
        bottom, left = np.linalg.norm(q[2] - q[3]), np.linalg.norm(q[3] - q[0])
        if min(top, right, bottom, left) <= 0:
            continue
        if max(top, bottom) > aspect_tol * min(top, bottom) or max(left, right) > aspect_tol * min(left, right):
            continue
        w, h = (top + bottom) / 2, (left + right) / 2
        r = max(w, h) / min(w, h)
        if not (aspect / aspect_tol <= r <= aspect * aspect_tol):
            continue
        x, y = q[:, 0], q[:, 1]
        area = 0.5 * abs(float(x @ np.roll(y, -1) - y @ np.roll(x, -1)))
        if area > best_area:
            best, best_area = (q, float(np.mean([a[2], b[2], c[2], d[2]]))), area
    return best


def rafts_from_box(out: np.ndarray, conf: AlignConf, aspect: float, one: bool,
                   heatmaps: int = BOX_HEATMAPS) -> list[tuple[np.ndarray, float]]:  # fmt: skip
    """The box network's output -> rafts [(image-ordered corners [4 x 2], score)] in its input
    pixels, best first. `one`: the image holds one raft (a seeding image), the largest
    quadrilateral of corner peaks down to ONE_RAFT_THRESHOLD when there is one (nqr_vision::align::detect)."""
    if one:
        low = [decode(out, k, heatmaps, min(ONE_RAFT_THRESHOLD, conf.box_threshold))[0] for k in range(4)]
        found = largest_raft(low, aspect)
        if found is not None:
            return [found]
    peaks_by_type = [decode(out, k, heatmaps, conf.box_threshold)[0] for k in range(4)]
    return group_rafts(peaks_by_type, aspect)


# A bench's missing raft: its neighbours' spacing says where it lies, and its own faint corner
# peaks (down to GUESS_THRESHOLD, within GUESS_REACH of its short side) where exactly. A raft
# whose peaks were too faint or whose grouping failed is then found; its grid fit decides.
GUESS_THRESHOLD = 0.05
GUESS_REACH = 0.3
# A guess's corners are partly inferred, so its grid must carry more of the proof: at least this
# share of the grid's vertices agreeing (a detected raft needs min_inliers). On adaptation farm
# 3102 the one guess that fitted a cell off had 0.54, the lowest right one 0.71.
GUESS_INLIERS = 0.65


def _axes(q: np.ndarray) -> np.ndarray:
    """An image-ordered quadrilateral's mean top and left sides as the columns of a 2 x 2 matrix."""
    return np.stack([((q[1] - q[0]) + (q[2] - q[3])) / 2, ((q[3] - q[0]) + (q[2] - q[1])) / 2], 1)


def bench_guesses(peaks: list[np.ndarray], size: tuple[float, float], rafts: list[tuple[np.ndarray, float]],
                  most: int) -> list[np.ndarray]:  # fmt: skip
    """A bench image's rafts and its corner peaks by type down to GUESS_THRESHOLD (each [N x 3],
    best first), in box-input pixels of an image `size` (w, h) -> image-ordered corners where the
    bench's lattice leaves a hole, each moved onto the surest peak of its type near it
    (nqr_vision::align::detect::bench_guesses). Holes only inside the rafts found: a missing end
    row could lie on either side."""
    quads = [np.asarray(q, np.float64) for q, _ in rafts[:most]]
    if len(quads) < 2 or len(quads) >= most:
        return []
    centres = np.array([q.mean(0) for q in quads])
    steps: list[list[np.ndarray]] = [[], []]  # to a neighbour along the top side, along the left
    for i, q in enumerate(quads):
        axes = _axes(q)
        if abs(np.linalg.det(axes)) < 1e-9:
            continue
        for j in range(len(quads)):
            d = centres[j] - centres[i]
            st = np.linalg.solve(axes, d)
            for k in range(2):
                if abs(st[1 - k]) < 0.25 and 1.0 <= abs(st[k]) <= 1.6:
                    steps[k].append(d * np.sign(st[k]))
    if not steps[0] and not steps[1]:
        return []
    found = [np.median(np.array(s), axis=0) for s in steps if s]
    if len(found) == 1:  # one line of rafts: nothing is known across it
        found.append(np.array([-found[0][1], found[0][0]]) * 1e3)
    B = np.stack(found, 1)
    if abs(np.linalg.det(B)) < 1e-9:
        return []
    k = np.linalg.solve(B, (centres - centres[0]).T).T
    K = np.round(k)
    on = np.abs(k - K).max(1) < 0.25
    if on.sum() < 2:
        return []
    lo, hi = K[on].min(0).astype(int), K[on].max(0).astype(int)
    if (hi - lo + 1).prod() > most:
        return []
    taken = {(int(a), int(b)) for a, b in K[on]}
    w, h = size
    step = np.linalg.norm(found[0])
    guesses = []
    for a in range(lo[0], hi[0] + 1):
        for b in range(lo[1], hi[1] + 1):
            p = centres[0] + B @ np.array([a, b], np.float64)
            if (a, b) in taken or np.linalg.norm(centres - p, axis=1).min() < 0.5 * step:
                continue
            n = int(np.argmin(np.linalg.norm(centres - p, axis=1)))
            q = quads[n] + (p - centres[n])
            if q.min() < 0 or q[:, 0].max() > w - 1 or q[:, 1].max() > h - 1:
                continue
            reach = GUESS_REACH * min(np.linalg.norm(q[1] - q[0]), np.linalg.norm(q[3] - q[0]))
            moved = {}
            for c in range(4):
                if len(peaks[c]):
                    near = np.nonzero(np.linalg.norm(peaks[c][:, :2] - q[c], axis=1) <= reach)[0]
                    if len(near):  # best first: the first is the surest
                        moved[c] = peaks[c][near[0], :2]
            if len(moved) < 2:
                continue
            shift = np.mean([moved[c] - q[c] for c in sorted(moved)], axis=0)
            guesses.append(np.array([moved.get(c, q[c] + shift) for c in range(4)]))
    return guesses


def detect_rafts(
    img: np.ndarray, lens: Lens, box_net, conf: AlignConf, aspect: float, most: int = 10,
    heatmaps: int = BOX_HEATMAPS,
) -> tuple[list[tuple[np.ndarray, float]], list[np.ndarray]]:  # fmt: skip
    """Raw image -> its rafts [(image-ordered corners [4 x 2] in undistorted pixels, score)],
    best first, at most `most`, and on a bench the lattice's holes (`bench_guesses`), which
    stand only if their grid fits. `most` 1: a seeding image (`rafts_from_box`)."""
    small, A = box_input(lens.undistort(img), conf.box_scale)
    out = np.asarray(box_net(small[None].astype(np.float32)))[0]
    found = rafts_from_box(out, conf, aspect, most == 1, heatmaps)[:most]
    guesses = []
    if 2 <= len(found) < most:  # only a bench with a hole needs the faint peaks (most benches are full)
        faint = [decode(out, c, heatmaps, GUESS_THRESHOLD)[0] for c in range(4)]
        guesses = bench_guesses(faint, (out.shape[2] * STRIDE, out.shape[1] * STRIDE), found, most)
    return [(apply_h(A, q), s) for q, s in found], [apply_h(A, q) for q in guesses]


def crop_for(img: np.ndarray, lens: Lens, corners_raft_order: np.ndarray, geo: CropGeometry, border: float):
    """The vertex net's input crop and its homography crop pixel -> undistorted pixel."""
    src = outline(geo.rows, geo.cols, border).astype(np.float32)
    H_box = cv2.getPerspectiveTransform(src, np.asarray(corners_raft_order, np.float32)).astype(np.float64)
    M = H_box @ geo.crop_to_raft()
    return warp_from_raw(img, lens, M, geo.size), H_box


def ransac_cells(conf: AlignConf, geo: CropGeometry) -> float:
    """The grid fit's RANSAC threshold in cells: `conf.ransac_px`, but at least one output pixel
    of the vertex network. Its sub-pixel offsets are learned on the looks it was trained on; on
    another farm's look its peaks are only as good as its output grid (docs/models.md)."""
    return max(conf.ransac_px, STRIDE / geo.ppc)


def fit_raft(
    img: np.ndarray, lens: Lens, corners_img_order: np.ndarray, vertex_net, geo: CropGeometry, border: float,
    conf: AlignConf,
) -> RaftFit:  # fmt: skip
    """Crop one detected raft, find its grid vertices and fit the grid; rejected fits say why."""
    rows, cols = geo.rows, geo.cols
    corners = raft_order(corners_img_order)
    corners_raw = lens.distort_points(corners)
    crop, H_box = crop_for(img, lens, corners, geo, border)
    out = np.asarray(vertex_net(crop[None].astype(np.float32)))[0]
    pts, _ = decode(out, 0, 1, conf.vertex_threshold)
    # Peaks in undistorted image pixels (through the crop's homography).
    seen_all = apply_h(H_box @ geo.crop_to_raft(), pts[:, :2]) if len(pts) else np.zeros((0, 2))
    total = (rows + 1) * (cols + 1)
    cell = np.linalg.norm(apply_h(H_box, np.array([[1.0, 0.0]])) - apply_h(H_box, np.zeros((1, 2))))
    fail = RaftFit(corners_raw, None, None, 0, 0, 0.0)
    # Assign peaks to grid vertices in the current estimate of the raft frame, fit, and repeat:
    # a box corner that was only guessed (a raft that touches another) can be a cell off, and
    # the part of the grid near the corners that were seen pulls the rest into place.
    H, best, inl = H_box, {}, np.zeros(0, bool)
    cv2.setRNGSeed(0)  # RANSAC draws from OpenCV's global generator: same raft, same fit, whatever ran before
    for _ in range(conf.fit_rounds):
        uv = apply_h(np.linalg.inv(H), seen_all)
        grid = np.round(uv)
        near = np.linalg.norm(uv - grid, axis=1) <= conf.vertex_assign
        inside = (grid[:, 0] >= 0) & (grid[:, 0] <= cols) & (grid[:, 1] >= 0) & (grid[:, 1] <= rows)
        best = {}
        for n in np.nonzero(near & inside)[0]:  # pts are best first: keep the strongest peak per vertex
            best.setdefault((int(grid[n, 0]), int(grid[n, 1])), int(n))
        if len(best) < 8:
            break
        keys = np.array(list(best.keys()), np.float64)
        seen = seen_all[list(best.values())]
        H_new, mask = cv2.findHomography(keys, seen, cv2.RANSAC, max(ransac_cells(conf, geo) * cell, 0.5))
        if H_new is None:
            break
        inl = mask.ravel().astype(bool)
        H = fit_grid(keys[inl], seen[inl])
    fail.detected, fail.inliers = len(best), int(inl.sum())
    if len(best) < conf.min_inliers * total:
        fail.reason = f"only {len(best)} of {total} grid vertices found"
        return fail
    if inl.sum() < conf.min_inliers * total:
        fail.reason = f"only {int(inl.sum())} of {total} grid vertices agree on one grid"
        return fail
    # A grid off by a whole cell is off at every corner (a guessed corner is off at one or two), from
    # the rim and from the grid's edge alike: at least 0.73 cells with a 0.375-cell rim. The box
    # network may take the edge for the rim (a dark rim on a dark tray), so the nearer counts.
    drift = min(np.linalg.norm(apply_h(H, outline(rows, cols, b)) - corners, axis=1).min() / cell
                for b in (border, 0.0))  # fmt: skip
    if drift > 0.5:
        fail.reason = f"fitted grid is {drift:.2f} cells away from every detected raft corner (rim or edge)"
        return fail
    keys = np.array(list(best.keys()), np.float64)
    seen = seen_all[list(best.values())]
    vertices = lens.distort_points(apply_h(H, grid_points(rows, cols)))
    score = float(inl.sum() / total)
    raw_peaks = dict(zip(best.keys(), lens.distort_points(seen), strict=True))
    return RaftFit(corners_raw, H, vertices, int(inl.sum()), len(best), score, peaks=raw_peaks)


def align_image(
    img: np.ndarray, lens: Lens, box_net, vertex_net, geo: CropGeometry, border: float, conf: AlignConf,
    max_rafts: int,
) -> list[RaftFit]:  # fmt: skip
    """Every raft in a raw image, at most `max_rafts` (10 on a bench, 1 in a seeding image)."""
    aspect = (geo.cols + 2 * border) / (geo.rows + 2 * border)
    found, guesses = detect_rafts(img, lens, box_net, conf, aspect, max_rafts)
    fits = [fit_raft(img, lens, c, vertex_net, geo, border, conf) for c, _ in found]
    guessed = (fit_raft(img, lens, c, vertex_net, geo, border, conf) for c in guesses)
    return fits + [f for f in guessed if f.ok and f.score >= GUESS_INLIERS]  # else the guess was nothing
