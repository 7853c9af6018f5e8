"""The dataset reader and the reference cell warp."""

import json

import cv2
import numpy as np
import pytest

from nqr_train.dataset import DatasetError, Farm, normalize_raft, rotate_180


def test_normalize_raft_undoes_a_known_homography():
    rows, cols, px = 2, 3, 16
    # A "raft image" whose pixel value encodes its raft-frame position.
    src = np.zeros((rows * px, cols * px), np.float32)
    src[:] = np.arange(cols * px)[None, :]
    H = np.array([[2.0, 0.3, 40.0], [0.1, 1.8, 30.0], [1e-4, 2e-4, 1.0]])
    img = cv2.warpPerspective(src, H, (300, 200), flags=cv2.INTER_LINEAR)
    r, c = np.mgrid[0 : rows + 1, 0 : cols + 1]
    verts_norm = np.stack([c.ravel() * px - 0.5, r.ravel() * px - 0.5], axis=1).astype(np.float32)
    verts = cv2.perspectiveTransform(verts_norm[None], H)[0]
    out = normalize_raft(img, verts, rows, cols, px)
    inner = (slice(2, -2), slice(2, -2))
    assert np.abs(out[inner] - src[inner]).mean() < 0.3


def test_rotate_180_reverses_the_vertex_order():
    v = np.arange(12 * 2).reshape(12, 2)
    assert (rotate_180(rotate_180(v)) == v).all()
    assert (rotate_180(v)[0] == v[-1]).all()


def test_missing_and_foreign_datasets_are_named(tmp_path):
    with pytest.raises(DatasetError, match="farm.json: file not found"):
        Farm.open(tmp_path)
    (tmp_path / "farm.json").write_text(json.dumps({"format": "nqr-farm", "version": 99}))
    with pytest.raises(DatasetError, match="version 99"):
        Farm.open(tmp_path)
    (tmp_path / "farm.json").write_text("{not json")
    with pytest.raises(DatasetError, match="invalid JSON"):
        Farm.open(tmp_path)


def test_corrupt_image_is_an_error_naming_the_file(small_farm, tmp_path):
    f = Farm.open(small_farm)
    lab = f.seeding_labels()[0]
    f.image(lab["image"])  # the real one reads
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"\xff\xd8 truncated")
    f.root = tmp_path
    with pytest.raises(DatasetError, match="bad.jpg"):
        f.image("bad.jpg")


def test_label_files_are_needed_unless_an_unlabelled_farm_is_expected(small_farm, tmp_path):
    from test_label import _unlabelled_copy

    f = Farm.open(_unlabelled_copy(small_farm, tmp_path / "farm"))
    with pytest.raises(DatasetError, match="seeding.jsonl: file not found"):
        f.seeding_labels()  # training and scoring
    assert f.seeding_labels(missing_ok=True) == [] and f.growing_labels(missing_ok=True) == []
    (f.root / "labels").mkdir()
    (f.root / "labels" / "growing.jsonl").symlink_to(tmp_path / "gone")
    with pytest.raises(DatasetError, match="growing.jsonl"):  # a dangling link is not "none yet"
        f.growing_labels(missing_ok=True)


def test_a_calibration_names_a_lens_model_both_sides_read():
    from nqr_train.align import Lens

    cal = {"model": "opencv-pinhole", "width": 64, "height": 48, "K": [[50, 0, 31.5], [0, 50, 23.5], [0, 0, 1]],
           "dist": [0.0] * 5}  # fmt: skip
    assert not Lens.from_calibration(cal).fisheye
    assert Lens.from_calibration({**cal, "model": "opencv-fisheye", "dist": [0.0] * 4}).fisheye
    for model in ("fisheye", None):
        with pytest.raises(ValueError, match="not supported"):
            Lens.from_calibration({**cal, "model": model})
    # A principal point outside the image is no camera's (nqr_core refuses it too).
    with pytest.raises(ValueError, match="principal point"):
        Lens.from_calibration({**cal, "K": [[50, 0, 70.0], [0, 50, 23.5], [0, 0, 1]]})
