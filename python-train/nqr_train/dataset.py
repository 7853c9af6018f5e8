"""Reading a farm dataset directory (docs/dataset.md): simulated or exported by a real farm.

What a robot may see (images, camera calibration, capture times) and what only
training and scoring may use (labels, truth) are read by separate functions, so a
pipeline cannot reach the truth by accident.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

DATASET_VERSION = 1  # farm.json's "version" that this code reads and writes (docs/dataset.md)


class DatasetError(Exception):
    """A dataset file is missing or malformed; the message names the file."""


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: invalid JSON ({e})") from None


def _read_jsonl(path: Path, missing_ok: bool = False) -> list[dict]:
    if not os.path.lexists(path):  # a dangling link is read, and named as missing
        if missing_ok:
            return []
        raise DatasetError(f"{path}: file not found")
    try:
        text = path.read_text()
    except OSError as e:
        raise DatasetError(f"{path}: {e.strerror or e}") from None
    out = []
    for n, line in enumerate(text.splitlines(), 1):
        if line.strip():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise DatasetError(f"{path}:{n}: invalid JSON ({e})") from None
    return out


@dataclass
class Farm:
    root: Path
    meta: dict

    @classmethod
    def open(cls, root: str | Path) -> Farm:
        root = Path(root)
        meta = _read_json(root / "farm.json")
        if meta.get("format") != "nqr-farm":
            raise DatasetError(f"{root / 'farm.json'}: not an nqr-farm dataset (format={meta.get('format')!r})")
        if meta.get("version") != DATASET_VERSION:
            raise DatasetError(
                f"{root / 'farm.json'}: dataset version {meta.get('version')}, this code reads {DATASET_VERSION}"
            )
        return cls(root, meta)

    @property
    def rows(self) -> int:
        return int(self.meta["grid"]["rows"])

    @property
    def cols(self) -> int:
        return int(self.meta["grid"]["cols"])

    def camera(self, robot: str) -> dict:
        for r in self.meta["robots"]:
            if r["name"] == robot:
                return _read_json(self.root / r["camera"])
        raise DatasetError(f"{self.root / 'farm.json'}: no robot named {robot!r}")

    def image(self, rel: str) -> np.ndarray:
        path = self.root / rel
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise DatasetError(f"{path}: missing or not a readable image")
        return img

    # Labels and truth: training and scoring only.
    # Training and scoring need the label files (missing_ok=False); a farm's own images
    # come without them until `nqr-train label` writes them (missing_ok=True: none yet).
    def seeding_labels(self, missing_ok: bool = False) -> list[dict]:
        return _read_jsonl(self.root / "labels" / "seeding.jsonl", missing_ok)

    def growing_labels(self, missing_ok: bool = False) -> list[dict]:
        return _read_jsonl(self.root / "labels" / "growing.jsonl", missing_ok)

    def correspondence(self) -> dict:
        return _read_json(self.root / "truth" / "correspondence.json")


def normalize_raft(image: np.ndarray, vertices: np.ndarray, rows: int, cols: int, cell_px: int) -> np.ndarray:
    """Warp every cell to a `cell_px` square and tile them: the normalized raft image.

    vertices: [(rows+1)*(cols+1) x 2] image pixels, row-major in the raft frame.
    Returns [rows*cell_px x cols*cell_px (x C)] of the image's dtype. Each cell gets its
    own homography from its four vertices, so lens distortion is followed piecewise.
    """
    v = np.asarray(vertices, np.float32).reshape(rows + 1, cols + 1, 2)
    shape = (rows * cell_px, cols * cell_px) + image.shape[2:]
    out = np.zeros(shape, image.dtype)
    s = float(cell_px)
    # Pixel-centre convention: the cell's corners are at -0.5 and cell_px - 0.5.
    dst = np.array([[-0.5, -0.5], [s - 0.5, -0.5], [s - 0.5, s - 0.5], [-0.5, s - 0.5]], np.float32)
    for r in range(rows):
        for c in range(cols):
            src = np.array([v[r, c], v[r, c + 1], v[r + 1, c + 1], v[r + 1, c]], np.float32)
            H = cv2.getPerspectiveTransform(src, dst)
            out[r * cell_px : (r + 1) * cell_px, c * cell_px : (c + 1) * cell_px] = cv2.warpPerspective(
                image, H, (cell_px, cell_px), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
            )
    return out


def rotate_180(vertices: np.ndarray) -> np.ndarray:
    """Vertex list of the same raft read from the opposite corner (a raft turned 180°)."""
    return np.asarray(vertices)[::-1]
