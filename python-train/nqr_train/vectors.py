"""Shared test vectors: cases run once through the Python implementation of an
algorithm that Rust implements too, written to `tests/vectors/`. `cargo test` checks
that Rust gives the same answers and pytest that Python still does, so neither side can
drift from the other unnoticed.

  python -m nqr_train.vectors [--out tests/vectors]    rewrite them (then review the diff)
"""

import argparse
import json
from pathlib import Path

import numpy as np

from .align import group_corners

ROOT = Path(__file__).resolve().parents[2]


def _bench(rng: np.random.Generator) -> tuple[list[np.ndarray], dict]:
    """Corner peaks of a bench of rafts as the box network reports them: jittered,
    some missed, some rafts touching, a few false peaks; and the grouping's settings."""
    rows, cols = int(rng.integers(1, 4)), int(rng.integers(1, 5))
    long, short = float(rng.uniform(60, 160)), 0.0
    aspect = float(rng.choice([1.5, 12 / 8, 16 / 8, 20 / 10]))
    short = long / aspect
    turned = bool(rng.random() < 0.5)  # rafts lying the other way on the bench
    w, h = (short, long) if turned else (long, short)
    gap = float(rng.choice([0.0, rng.uniform(2, 30)]))  # 0: rafts touch
    angle = float(rng.normal(0, 0.05))
    c, s = np.cos(angle), np.sin(angle)
    corners: list[list[list[float]]] = [[], [], [], []]
    for r in range(rows):
        for k in range(cols):
            x0, y0 = 20 + k * (w + gap), 20 + r * (h + gap)
            quad = np.array([[x0, y0], [x0 + w, y0], [x0 + w, y0 + h], [x0, y0 + h]])
            quad = quad @ np.array([[c, -s], [s, c]]).T + rng.normal(0, 1.0, (4, 2))
            for t in range(4):
                if rng.random() < 0.12:
                    continue  # missed by the network
                corners[t].append([*quad[t], float(rng.uniform(0.3, 1.0))])
    for _ in range(int(rng.integers(0, 3))):  # false peaks
        t = int(rng.integers(0, 4))
        corners[t].append([float(rng.uniform(0, 600)), float(rng.uniform(0, 500)), float(rng.uniform(0.3, 0.6))])
    peaks = [np.array(c, dtype=np.float64).reshape(-1, 3) for c in corners]
    settings = {
        "aspect": aspect,
        "aspect_tol": 1.35,
        "max_side": float(rng.choice([np.inf, 1.3 * long])),
        "size": [long, short] if rng.random() < 0.5 else None,
    }
    return peaks, settings


def group_corners_cases(n: int = 60, seed: int = 1) -> list[dict]:
    rng = np.random.default_rng(seed)
    cases = []
    for _ in range(n):
        peaks, st = _bench(rng)
        size = tuple(st["size"]) if st["size"] else None
        rafts = group_corners(peaks, st["aspect"], st["aspect_tol"], st["max_side"], size)
        cases.append({
            "corners": [p.tolist() for p in peaks],
            **{k: (None if v == np.inf else v) for k, v in st.items()},
            "rafts": [{"corners": np.asarray(q, float).tolist(), "score": float(sc)} for q, sc in rafts],
        })  # fmt: skip
    return cases


VECTORS = {"group_corners": group_corners_cases}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=ROOT / "tests" / "vectors")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    for name, make in VECTORS.items():
        cases = make()
        (a.out / f"{name}.json").write_text(json.dumps({"algorithm": name, "made_by": "python -m nqr_train.vectors",
                                                        "cases": cases}, indent=None) + "\n")  # fmt: skip
        print(f"{name}: {len(cases)} cases, {sum(len(c['rafts']) for c in cases)} rafts")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
