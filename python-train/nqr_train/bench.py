"""Side-by-side references for the Rust benchmarks (`scripts/bench`).

`pipeline`: the grower and seeder pipelines of the paper's Table III driven from Python with
onnxruntime and OpenCV (the reference alignment in `align.py`, the same models and thread count
as the Rust pipeline), per stage, median milliseconds over repeated runs on the same images.

`ranking`: one seeding raft (two readings) ranked against N candidate codes over 10 passes at
16 floats and 10 at 128 with faiss `IndexFlatL2`, the codes written to an .npz file the Rust
benchmark reads, so both rank the same vectors.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from . import align, locations
from .dataset import Farm
from .evaluate import Models

DIMS = [16] * 10 + [128] * 10


def bench_images(farm: Farm) -> dict[str, tuple[str, str]]:
    """The first seeding image, and the first bench image holding the most rafts: side -> (image, robot)."""
    s = farm.seeding_labels()[0]
    benches = [g for g in farm.growing_labels() if g["capture"] == 0]
    g = max(benches, key=lambda lab: len(lab["rafts"]))
    return {"seeding_image": (s["image"], s["robot"]), "bench_image": (g["image"], g["robot"])}


def _median_ms(runs: list[dict[str, float]]) -> dict[str, float]:
    return {k: float(np.median([r[k] for r in runs])) for k in runs[0]}


def pipeline(data: Path, models_dir: Path, threads: int = 2, repeats: int = 10) -> dict:
    farm = Farm.open(data)
    models = Models(models_dir, threads=threads)
    conf = align.AlignConf(box_scale=int(models.conf("box")["box_scale"]))
    border = float(models.conf("box")["border"])
    rows, cols = farm.rows, farm.cols
    cell_px = int(models.entries["matching_G_patches.onnx"]["patch_px"])
    out = {"threads": threads, "repeats": repeats}
    for name, (image, robot) in bench_images(farm).items():
        side = "S" if name == "seeding_image" else "G"
        img = farm.image(image)
        lens = align.Lens.from_calibration(farm.camera(robot))
        geo = align.CropGeometry(rows, cols, int(models.conf(f"vertex_{side}")["crop_ppc"]))
        box, vnet = models.keypoint("box"), models.keypoint(f"vertex_{side}")
        embed16 = models.embedder(side, 16)
        aspect = (geo.cols + 2 * border) / (geo.rows + 2 * border)
        runs, rafts = [], 0
        for _ in range(repeats + 1):  # the first run warms up (undistortion maps, ORT sessions)
            t = {}
            t0 = time.perf_counter()
            und = lens.undistort(img)
            t["undistort"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            small, A = align.box_input(und, conf.box_scale)
            heat = box(small[None].astype(np.float32))[0]
            peaks = [align.decode(heat, k, align.BOX_HEATMAPS, conf.box_threshold)[0] for k in range(4)]
            groups = align.group_corners(peaks, aspect)
            if len(groups) >= 3:
                sides = np.array(
                    [sorted([np.linalg.norm(q[1] - q[0]), np.linalg.norm(q[3] - q[0])]) for q, _ in groups]
                )
                short, long = np.median(sides, axis=0)
                groups = align.group_corners(peaks, aspect, max_side=1.2 * long, size=(long, short))
            found = [align.apply_h(A, q) for q, _ in groups][: 1 if side == "S" else 10]
            t["bbox_nn"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            fits = [align.fit_raft(img, lens, c, vnet, geo, border, conf) for c in found]
            t["vertex_nn"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            normalized = [align.normalize(img, lens, f.H, rows, cols, cell_px) for f in fits if f.ok]
            t["patch_extraction"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            if normalized:
                readings = normalized + ([r[::-1, ::-1] for r in normalized] if side == "S" else [])
                feats = models.features(side, np.stack(readings))
                loc = locations.pass_locations(0, rows * cols, models.patches)
                embed16(feats[:, loc])
            t["matching_nn"] = time.perf_counter() - t0
            t["total"] = sum(t.values())
            runs.append({k: 1e3 * v for k, v in t.items()})
            rafts = len(normalized)
        out[name] = {"image": image, "rafts": rafts, "median_ms": _median_ms(runs[1:])}
    return out


def write_codes(path: Path, candidates: int = 30000, seed: int = 0) -> None:
    """Unit-length codes: per pass, 2 query readings and `candidates` candidate codes."""
    rng = np.random.default_rng(seed)
    arrays = {}
    for c, d in enumerate(DIMS):
        for name, n in (("query", 2), ("candidates", candidates)):
            x = rng.standard_normal((n, d)).astype(np.float32)
            arrays[f"{name}_{c}"] = x / np.linalg.norm(x, axis=1, keepdims=True)
    np.savez(path, **arrays)


def ranking(path: Path, repeats: int = 10, threads: int = 1) -> dict:
    """faiss IndexFlatL2: per pass, both readings against every candidate; mean of the nearer reading."""
    import faiss

    faiss.omp_set_num_threads(threads)
    z = np.load(path)
    n = z["candidates_0"].shape[0]
    passes = [(z[f"query_{c}"], z[f"candidates_{c}"]) for c in range(len(DIMS))]

    def run() -> np.ndarray:
        total = np.zeros((2, n), np.float64)
        for q, cand in passes:
            index = faiss.IndexFlatL2(cand.shape[1])
            index.add(cand)
            dist, ids = index.search(q, n)  # squared L2, every candidate, sorted
            for r in range(2):
                total[r, ids[r]] += np.sqrt(np.maximum(dist[r], 0))
        return np.argsort(total.min(axis=0) / len(passes))

    run()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        order = run()
        times.append(1e3 * (time.perf_counter() - t0))
    return {"candidates": n, "passes": len(DIMS), "threads": threads, "median_ms": float(np.median(times)),
            "best": int(order[0])}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m nqr_train.bench")
    sub = p.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("pipeline")
    a.add_argument("--data", type=Path, required=True)
    a.add_argument("--models", type=Path, default=Path("models"))
    a.add_argument("--threads", type=int, default=2)
    a.add_argument("--repeats", type=int, default=10)
    b = sub.add_parser("codes")
    b.add_argument("--out", type=Path, required=True)
    b.add_argument("--candidates", type=int, default=30000)
    r = sub.add_parser("ranking")
    r.add_argument("--codes", type=Path, required=True)
    args = p.parse_args(argv)
    if args.cmd == "pipeline":
        print(json.dumps(pipeline(args.data, args.models, args.threads, args.repeats), indent=2))
    elif args.cmd == "codes":
        write_codes(args.out, args.candidates)
    else:
        print(json.dumps(ranking(args.codes), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
