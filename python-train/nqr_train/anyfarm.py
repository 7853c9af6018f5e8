"""`nqr-train any-farm`: the figures of docs/results.md, "Any farm", in one command.

Zero-shot: every model set given is scored by `nqr-tools eval` (the robots' code) on
every scoring farm. Adaptation: `nqr-train adapt` fits the base set to the adaptation
farm with each number of labelled images, and each adapted set is scored on the
first scoring farm: another farm of the same look, never used to adapt. Writes
`OUT/any-farm.json`, `OUT/any-farm.md` and `OUT/adapt.png`.
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

from . import adapt
from .farmrun import PROFILE, binary


def score(data: Path, models: Path, out_dir: Path, plant_cover: str = "network") -> dict:
    """`nqr-tools eval` figures of one model set on one farm (no minimum alignment: it is reported);
    its whole JSON goes to `out_dir`."""
    out = out_dir / f"eval-{models.parent.name}-{models.name}-{data.name}.json"
    res = subprocess.run([str(binary("nqr-tools", PROFILE)), "eval", "--data", str(data), "--models", str(models),
                          "--json", str(out), "--min-aligned", "0", "--plant-cover", plant_cover],
                         capture_output=True, text=True)  # fmt: skip
    if res.returncode != 0:
        raise RuntimeError(f"nqr-tools eval {data} {models}: {res.stderr.strip()[-2000:]}")
    r = json.loads(out.read_text())
    paper = next(t for t in r["table4"] if t["alpha"] not in ("inf", "-inf") and abs(t["alpha"] - 0.3) < 1e-6
                 and t["contention"] is None)  # fmt: skip
    a = r["alignment"]
    sp = r.get("seed_plant") or {}
    return {
        "farm": str(data), "models": str(models), "queries": r["queries"], "candidates": r["candidates"],
        "seeding_aligned": a["seeding"]["aligned_share"], "growing_aligned": a["growing"]["aligned_share"],
        "seeding_found": a["seeding"]["detection_accuracy"], "growing_found": a["growing"]["detection_accuracy"],
        "top1_F128_multi": r["table2"]["F128"]["multi"]["top1"], "top1_F16_multi": r["table2"]["F16"]["multi"]["top1"],
        "one_vs_one_F128": r["table2"]["F128"]["one_vs_one"], "top1_policy": paper["top1"],
        "one_to_one_top1_F128": r["table2"]["F128"].get("one_to_one_top1"),
        "plant_cover": sp.get("plant_cover"), "seed_plant_top1": (sp.get("top") or {}).get("top1"),
        "seed_plant_one_to_one_top1": sp.get("one_to_one_top1"),
        "seed_plant_top1_in_window": (sp.get("in_window") or {}).get("top1"),
        **_fused_seeder((sp.get("in_window") or {}).get("fused_seeder") or {}),
    }  # fmt: skip


def _fused_seeder(f: dict) -> dict:
    """A seeder matching by both, replayed: top-1 in the window, decisions at its default margin
    and its answers (each seeding raft's decision, or for a "no match" the best grow raft left)."""
    d = f.get("decisions") or {}
    return {"fused_seeder_top1": f.get("top1"), "fused_seeder_margin": d.get("margin"),
            "fused_seeder_decided": d.get("decided"), "fused_seeder_right": d.get("right"),
            "fused_seeder_answer_top1": d.get("answer_top1")}  # fmt: skip


def main(model_sets: list[Path], scoring: list[Path], base: Path | None, base_models: Path | None,
         adapt_farm: Path | None, labels: list[int], out: Path, conf: adapt.AdaptConf, seed_labels: int = 0,
         plant_cover: str = "network") -> dict:  # fmt: skip
    if adapt_farm is not None and adapt_farm.resolve() in {d.resolve() for d in scoring}:
        raise ValueError(f"{adapt_farm}: the adaptation farm is also a scoring farm; score on another farm")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    res: dict = {"zero_shot": [], "adapted": []}
    for m in model_sets:
        for d in scoring:
            row = score(d, m, out, plant_cover)
            print(json.dumps(row), flush=True)
            res["zero_shot"].append(row)
            _write(res, out)
    if adapt_farm is not None and base is not None and base_models is not None:
        for n in labels:
            dst = out / f"adapted-{n}"
            c = adapt.AdaptConf(**{**conf.__dict__, "labels": n, "seed_labels": min(seed_labels, n // 2)})
            rep = adapt.main(adapt_farm, base, base_models, dst, c, progress=False)
            row = {"labels": n, "seed_labelled": rep["labels"]["seed_images"], "seeds_labelled": rep["labels"]["seeds"],
                   "adapt_seconds": rep["seconds"], "rounds": (rep["matching"] or {}).get("rounds", []),
                   "cut": rep["cut"], "alignment_guard": rep.get("alignment_guard"),
                   **score(scoring[0], dst, out, plant_cover)}  # fmt: skip
            print(json.dumps({k: v for k, v in row.items() if k != "rounds"}), flush=True)
            res["adapted"].append(row)
            _write(res, out)
    res["seconds"] = round(time.time() - t0, 1)
    _write(res, out)
    return res


def _na(x) -> str:
    return "n/a" if x is None else f"{x}"


def _write(res: dict, out: Path) -> None:
    (out / "any-farm.json").write_text(json.dumps(res, indent=2) + "\n")
    lines = ["| models | farm | seeding aligned % | growing aligned % | queries x candidates | top-1 F128 multi | "
             "top-1 F16 multi | policy top-1 (α 0.3) | seed-plant top-1 (in the germination window) | "
             "fused seeder top-1 in the window; decided (right); answers right |",
             "|---" * 10 + "|"]  # fmt: skip
    for r in res["zero_shot"]:
        lines.append(f"| {r['models']} | {r['farm']} | {_pct(r['seeding_aligned'])} | {_pct(r['growing_aligned'])} | "
                     f"{r['queries']} x {r['candidates']} | {_na(r['top1_F128_multi'])} | {_na(r['top1_F16_multi'])} | "
                     f"{_na(r['top1_policy'])} | {_sp(r)} | {_fs(r)} |")  # fmt: skip
    if res["adapted"]:
        lines += ["", "| labelled images (with seeds) | hand-matched pairs | seeding aligned % | growing aligned % | "
                  "top-1 F128 multi | policy top-1 (α 0.3) | last round's pairs (precision) | seed-plant top-1 (in the "
                  "germination window) | fused seeder top-1 in the window; decided (right); answers right |",
                  "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        rows = sorted(res["adapted"], key=lambda r: r["labels"])
        for r in rows:
            last = [x for x in r["rounds"] if "pairs" in x][-1:] or [{}]
            prec = last[0].get("pair_precision")
            lines.append(f"| {r['labels']} ({r['seed_labelled']}) | 0 | {_pct(r['seeding_aligned'])} | "
                         f"{_pct(r['growing_aligned'])} | {_na(r['top1_F128_multi'])} | {_na(r['top1_policy'])} | "
                         f"{last[0].get('pairs', 'n/a')} ({_pct(prec)}) | {_sp(r)} | {_fs(r)} |")  # fmt: skip
        _plot(rows, out / "adapt.png")
    (out / "any-farm.md").write_text("\n".join(lines) + "\n")


def _sp(r: dict) -> str:
    return f"{_na(r.get('seed_plant_top1'))} ({_na(r.get('seed_plant_top1_in_window'))})"


def _fs(r: dict) -> str:
    return (f"{_na(r.get('fused_seeder_top1'))}; {_na(r.get('fused_seeder_decided'))} "
            f"({_na(r.get('fused_seeder_right'))}); {_na(r.get('fused_seeder_answer_top1'))}")  # fmt: skip


def _pct(x) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}"


def _plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    xs = [r["labels"] for r in rows]
    ax.plot(xs, [r["top1_F128_multi"] for r in rows], "o-", label="codes: multi-pass top-1 (F=128)")
    if any(r.get("seed_plant_top1") is not None for r in rows):
        ax.plot(xs, [r.get("seed_plant_top1") for r in rows], "^-", label="seed-plant top-1")
    if any(r.get("fused_seeder_top1") is not None for r in rows):
        ax.plot(xs, [r.get("fused_seeder_top1") for r in rows], "v-", label="fused seeder top-1 (in window)")
    ax.plot(xs, [100 * (r["growing_aligned"] or 0) for r in rows], "s--", label="grow rafts aligned %")
    ax.set_xlabel("labelled images (0 hand-matched pairs)")
    ax.set_ylabel("%")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
