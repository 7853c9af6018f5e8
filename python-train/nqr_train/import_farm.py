"""`nqr-train import`: a farm's own camera folders as a dataset (docs/dataset.md).

A farm has, per robot, the folder its camera writes into and the camera's
calibration. This writes the dataset around them: `farm.json` (grid, bench, robots,
every capture with its time), `cameras/`, and `seeding/<robot>/`, `growing/<robot>/`
linking (or, with `copy`, copying) the images. A capture's time is its file's
modification time, as the daemons take it (`nqr_node::watch`), so the dataset
orders captures the way the robots did. Nothing is labelled: `nqr-train label`
writes `labels/`.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from datetime import UTC, datetime
from pathlib import Path

import cv2

from .dataset import DATASET_VERSION, DatasetError

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png"}
ROBOT_NAME = re.compile(r"^[A-Za-z0-9_-]{1,32}$")  # docs/dataset.md, "Names"


def _iso(ts: float) -> str:
    return datetime.fromtimestamp(ts, UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def _robots(parent: Path, role: str) -> dict[str, list[Path]]:
    """Each robot folder under `parent` and its images, oldest first (ties by name)."""
    if not parent.is_dir():
        raise DatasetError(f"{parent}: not a directory (one folder per {role}, named after it)")
    out = {}
    for d in sorted(p for p in parent.iterdir() if p.is_dir()):
        if not ROBOT_NAME.match(d.name):
            raise DatasetError(f"{d}: {d.name!r} is not a robot name (1-32 of A-Z a-z 0-9 _ -)")
        # As the daemons' camera watch: hidden files are not captures.
        images = [p for p in d.iterdir()
                  if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")]  # fmt: skip
        if not images:
            raise DatasetError(f"{d}: no .jpg, .jpeg or .png image")
        out[d.name] = sorted(images, key=lambda p: (p.stat().st_mtime_ns, p.name))
    if not out:
        raise DatasetError(f"{parent}: no robot folder (one folder per {role}, named after it)")
    return out


def _calibration(path: Path, image: Path) -> dict:
    """A robot's calibration, checked against one of its images."""
    if not path.exists():
        raise DatasetError(f"{path}: file not found (every robot needs its camera's calibration, docs/dataset.md)")
    # K and dist are checked where the robots read them (`nqr-tools dataset-info`); here,
    # what only the images can tell: that the calibration is for this camera's size.
    try:
        cal = json.loads(path.read_text())
        K, dist, w, h = cal["K"], cal["dist"], int(cal["width"]), int(cal["height"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise DatasetError(f"{path}: not a camera calibration ({e})") from None
    img = cv2.imread(str(image), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"{image}: missing or not a readable image")
    if (img.shape[1], img.shape[0]) != (w, h):
        raise DatasetError(f"{path}: calibrated for {w} x {h}, but {image} is {img.shape[1]} x {img.shape[0]}")
    return {"model": cal.get("model", "opencv-pinhole"), "width": w, "height": h, "K": K, "dist": dist}


def main(seeding: Path, growing: Path, cameras: Path, grid: tuple[int, int], bench: tuple[int, int], out: Path,
         copy: bool = False) -> dict:  # fmt: skip
    """Write the dataset at `out` (which must not exist yet); returns its counts."""
    rows, cols = grid
    if not (1 <= rows <= cols <= 64):
        raise DatasetError(f"grid {rows} x {cols}: rows and cols from 1 to 64, the long side as cols")
    if not (bench[0] >= 1 and bench[1] >= 1):
        raise DatasetError(f"bench {bench[0]} x {bench[1]}: at least 1 x 1")
    seeders, growers = _robots(Path(seeding), "seeder"), _robots(Path(growing), "grower")
    both = sorted(set(seeders) & set(growers))
    if both:
        raise DatasetError(f"{both[0]}: a folder under both {seeding} and {growing}; a robot has one role")
    out = Path(out)
    if out.exists():
        raise DatasetError(f"{out}: already exists (import writes a new dataset)")
    cals = {r: _calibration(Path(cameras) / f"{r}.json", imgs[0]) for r, imgs in {**seeders, **growers}.items()}
    tmp = out.with_name(out.name + ".importing")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "cameras").mkdir(parents=True)
    robots, captures = [], []
    for side, role, group in (("seeding", "seeder", seeders), ("growing", "grower", growers)):
        for robot, images in group.items():
            (tmp / "cameras" / f"{robot}.json").write_text(json.dumps(cals[robot], indent=1))
            entry = {"name": robot, "role": role, "camera": f"cameras/{robot}.json"}
            if role == "grower":
                entry["slots"] = bench[0] * bench[1]
            robots.append(entry)
            (tmp / side / robot).mkdir(parents=True)
            for img in images:
                dst = tmp / side / robot / img.name
                if copy:
                    shutil.copy2(img, dst)
                else:
                    os.symlink(img.resolve(), dst)
                rel = f"{side}/{robot}/{img.name}"
                captures.append({"image": rel, "robot": robot, "time": _iso(img.stat().st_mtime)})
    meta = {"format": "nqr-farm", "version": DATASET_VERSION, "grid": {"rows": rows, "cols": cols},
            "bench": {"rows": bench[0], "cols": bench[1]}, "robots": robots, "captures": captures}  # fmt: skip
    (tmp / "farm.json").write_text(json.dumps(meta, indent=1))
    os.replace(tmp, out)
    return {"farm": str(out), "seeders": len(seeders), "growers": len(growers),
            "seeding_images": sum(len(v) for v in seeders.values()),
            "bench_images": sum(len(v) for v in growers.values())}  # fmt: skip
