"""Side-by-side references for the Rust benchmarks (`scripts/bench`).

`pipeline`: the grower and seeder pipelines of the paper's Table III driven from Python with
onnxruntime and OpenCV (the reference alignment in `align.py`, the same models and thread count
as the Rust pipeline), per stage, median milliseconds over repeated runs on the same images.

`ranking`: one seeding raft (two readings) ranked against N candidate codes over 10 passes at
16 floats and 10 at 128 with faiss `IndexFlatL2`, the codes written to an .npz file the Rust
benchmark reads, so both rank the same vectors.

`a72`: the grower's Table III on a Cortex-A72 (Raspberry Pi 4) estimated from what was
measured here (`scripts/bench-aarch64`): each stage's network FLOPs from the model manifest
at an effective A72 throughput taken from public Pi 4 CNN benchmarks, plus the stage's
remaining (non-network) time on this machine scaled by the A72-to-desktop slow-down the
paper's own Table III shows for its non-network stages.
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
            groups = align.rafts_from_box(heat, conf, aspect, one=side == "S")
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


# Effective Cortex-A72 CNN throughput, 4 threads, GFLOP/s (FLOP = 2 x multiply-add): ncnn on
# a Raspberry Pi 4, MobileNetV2 (0.60 GFLOP) in 72.6 ms -> 8.3; ResNet-18 (3.64 GFLOP) in
# 176 ms -> 20.7. Small-channel networks like ours sit at the low end.
A72_GFLOPS = (8.0, 20.0)
# The paper's Table III, Cortex-A72 over i7-8700K, for the stages that are not networks:
# undistort 3.0 / 0.6 s = 5x, patch extraction 2.6 / 0.2 s = 13x.
A72_SLOWDOWN = (5.0, 13.0)
PAPER_A72_S = {"undistort": 3.0, "bbox_nn": 9.9, "vertex_nn": 41.6, "patch_extraction": 2.6, "matching_nn": 6.0}
STAGES = ["undistort", "bbox_nn", "vertex_nn", "patch_extraction", "matching_nn"]


def stage_flops(manifest: dict, rafts: int) -> dict[str, float]:
    """Network FLOPs of each Table III stage for one bench image of `rafts` rafts (first pass)."""
    f = {m["file"]: m["flops_per_call"] for m in manifest["models"]}
    return {
        "undistort": 0.0,
        "bbox_nn": f["box.onnx"],
        "vertex_nn": rafts * f["vertex_G.onnx"],
        "patch_extraction": 0.0,
        "matching_nn": rafts * (f["matching_G_patches.onnx"] + f["matching_G_ens16.onnx"]),
    }


def a72(x86: dict, manifest: dict) -> dict:
    """The A72 estimate from `nqr-grower encode` output measured on this machine (x86)."""
    img = max(x86["images"], key=lambda i: sum(r["accepted"] for r in i["rafts"]))
    rafts = sum(r["accepted"] for r in img["rafts"])
    ms = img["median_ms"]
    flops = stage_flops(manifest, rafts)
    # This machine's ORT rate, from the one stage that is nothing but networks.
    x86_gflops = flops["matching_nn"] / 1e6 / ms["matching_nn"]
    out = {}
    for s in STAGES:
        nn_x86 = flops[s] / 1e6 / x86_gflops
        rest = max(ms[s] - nn_x86, 0.0)
        lo = flops[s] / 1e6 / A72_GFLOPS[1] + rest * A72_SLOWDOWN[0]
        hi = flops[s] / 1e6 / A72_GFLOPS[0] + rest * A72_SLOWDOWN[1]
        out[s] = {
            "gflop": round(flops[s] / 1e9, 3),
            "x86_ms": round(ms[s], 2),
            "x86_other_ms": round(rest, 2),
            "a72_ms": [round(lo, 1), round(hi, 1)],
            "paper_a72_ms": PAPER_A72_S[s] * 1e3,
        }
    total = [round(sum(out[s]["a72_ms"][i] for s in STAGES), 1) for i in (0, 1)]
    return {
        "image": img["image"],
        "rafts": rafts,
        "x86_threads": x86["threads"],
        "x86_ort_gflops": round(x86_gflops, 1),
        "assumed_a72_gflops": list(A72_GFLOPS),
        "assumed_a72_slowdown_other": list(A72_SLOWDOWN),
        "stages": out,
        "total_a72_ms": total,
        "paper_total_a72_ms": 64000.0,
        "speedup_over_paper": [round(64000.0 / total[1], 1), round(64000.0 / total[0], 1)],
    }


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
    e = sub.add_parser("a72")
    e.add_argument("--x86", type=Path, required=True, help="nqr-grower encode --repeat N output, on x86")
    e.add_argument("--models", type=Path, default=Path("models"))
    args = p.parse_args(argv)
    if args.cmd == "a72":
        manifest = json.loads((args.models / "manifest.json").read_text())
        print(json.dumps(a72(json.loads(args.x86.read_text()), manifest), indent=2))
    elif args.cmd == "pipeline":
        print(json.dumps(pipeline(args.data, args.models, args.threads, args.repeats), indent=2))
    elif args.cmd == "codes":
        write_codes(args.out, args.candidates)
    else:
        print(json.dumps(ranking(args.codes), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
