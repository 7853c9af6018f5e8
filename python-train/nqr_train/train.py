"""`nqr-train train --config CONFIG.yaml --out DIR`: train every network a robot runs.

The YAML file has three parts (see `python-train/configs/full.yaml`):

- `data.train`: the training farms, each a simulator spec (`preset`, `growers`,
  `seed`, `captures`) generated under `--farms` if missing, or a `path` to a farm
  directory (a real farm's export, docs/dataset.md);
- `models`: one entry per network (`box`, `vertex_S`, `vertex_G`, `seeds`,
  `seed_count`, `plants`, `matching`) with its architecture and training settings;
  absent entries are skipped (`seed_count` reads the `seeds` of the same run, or the
  ONNX detector its `detector` names);
- `seed`: the seed of every random stream, so a run is reproducible.

Each network is written as `DIR/<name>.pt` (weights + configuration) with its loss
log `DIR/<name>.log.json`; `DIR/train.json` records times and data.
"""

from __future__ import annotations

import hashlib
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import torch
import yaml
from tqdm import tqdm

from . import align
from . import train_keypoints as tk
from .dataset import DatasetError, Farm
from .models.keypoints import KeypointNet

KEYPOINT_MODELS = ("box", "vertex_S", "vertex_G", "seeds")
# Heatmap channels per keypoint model.
HEADS = {"box": align.BOX_HEATMAPS, "vertex_S": 1, "vertex_G": 1, "seeds": 1}


def farm_path(spec: dict, farms: Path) -> Path:
    if "path" in spec:
        return Path(spec["path"])
    name = f"{spec['preset']}-g{spec['growers']}-s{spec['seed']}-c{spec.get('captures', 6)}"
    if spec.get("set"):  # other settings, another farm
        name += "-" + hashlib.sha1("\n".join(sorted(spec["set"])).encode()).hexdigest()[:8]
    return farms / name


def ensure_farm(spec: dict, farms: Path, progress: bool) -> Path:
    """The farm directory of a spec, simulated first if it is not there yet."""
    d = farm_path(spec, farms)
    if "path" in spec or (d / "summary.json").exists():
        Farm.open(d)  # fails with a clear message when it is not a farm
        return d
    from .sim import config, farm

    overrides = {k: spec[k] for k in ("growers", "seed", "captures", "seeders") if k in spec}
    cfg = config.preset(spec.get("preset", "paper"), **overrides, **config.parse_overrides(spec.get("set", [])))
    print(f"simulating training farm {d}", file=sys.stderr)
    farm.generate(cfg, d, progress=progress)
    return d


def check_held_out(dirs: list[Path]) -> None:
    """Refuse a training farm that shows a held-out style family (sim/style.py HELD_OUT):
    the model set's zero-shot figures are measured on those families."""
    from .sim import style

    for d in dirs:
        params = d / "truth" / "params.json"
        if not params.exists():
            print(f"warning: {d}: no truth/params.json, so its style families cannot be checked "
                  "against the held-out ones", file=sys.stderr)  # fmt: skip
            continue
        seen = style.held_out_in_params(json.loads(params.read_text()))
        if seen:
            raise DatasetError(f"{d}: shows held-out style famil{'ies' if len(seen) > 1 else 'y'} "
                               f"{', '.join(seen)}; this config says held_out: true")  # fmt: skip


def load_config(path: Path) -> dict:
    try:
        cfg = yaml.safe_load(Path(path).read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    except yaml.YAMLError as e:
        raise DatasetError(f"{path}: invalid YAML ({e})") from None
    if not isinstance(cfg, dict) or "models" not in cfg or "data" not in cfg:
        raise DatasetError(f"{path}: expected keys 'data' and 'models'")
    known = [*KEYPOINT_MODELS, "seed_count", "plants", "matching", "ablation"]
    unknown = set(cfg["models"]) - set(known)
    if unknown:
        raise DatasetError(f"{path}: unknown model(s) {sorted(unknown)}; known: {known}")
    return cfg


def train_conf(m: dict, seed: int) -> tk.KeypointTrainConf:
    """A keypoint network's training settings from its config entry (or a checkpoint's conf)."""
    return tk.KeypointTrainConf(
        steps=int(m.get("steps", 1000)), batch=int(m.get("batch", 8)), lr=float(m.get("lr", 3e-3)),
        sigma=float(m.get("sigma", 1.0)), seed=seed, recolour=float(m.get("recolour", 0.0)),
        invert=float(m.get("invert", 0.0)),
    )  # fmt: skip


def train_keypoint_model(name: str, m: dict, dirs: list[Path], rows: int, cols: int, border: float, seed: int,
                         out: Path, progress: bool) -> dict:  # fmt: skip
    heatmaps = HEADS[name]
    conf = train_conf(m, seed)
    t0 = time.time()
    if name == "box":
        samples = tk.box_samples(dirs, int(m.get("box_scale", 5)), progress)
        counts = {k: len(v) for k, v in samples.items()}
        flips = False
    elif name.startswith("vertex"):
        side = name[-1]
        geo = align.CropGeometry(rows, cols, int(m["crop_ppc"]))
        samples = tk.vertex_samples(dirs, side, geo, border, float(m.get("corner_jitter_px", 3.0)),
                                    int(m.get("copies", 1)), seed, progress)  # fmt: skip
        counts, flips = len(samples), True
    else:
        samples = tk.seed_samples(dirs, int(m.get("cell_px", 64)), int(m.get("window", 128)),
                                  int(m.get("per_raft", 4)), int(m.get("max_rafts", 300)), seed, progress)  # fmt: skip
        counts, flips = len(samples), True
    prep = time.time() - t0
    density = bool(m.get("density", False))
    net = KeypointNet(tuple(m["widths"]), heatmaps, density)
    draw = tk.drawer(samples, conf.batch, conf.sigma, flips, density)
    net, seconds = tk.train_net(net, draw, conf, name, log=out / f"{name}.log.json")
    settings = {k: v for k, v in m.items() if k not in ("steps", "batch", "lr")}
    torch.save({"kind": name, "conf": {**settings, "heatmaps": heatmaps, "rows": rows,
                "cols": cols, "border": border}, "state": net.state_dict()}, out / f"{name}.pt")  # fmt: skip
    return {"samples": counts, "prepare_seconds": round(prep, 1), "train_seconds": round(seconds, 1)}


def train_plant_model(m: dict, dirs: list[Path], rows: int, cols: int, seed: int, out: Path, farms: Path,
                      progress: bool) -> dict:  # fmt: skip
    """The plant network; `m["data"]` (farm specs, as `data.train`) replaces the shared
    training farms: growth wants whole capture series, the other networks do not."""
    from . import train_plants

    t0 = time.time()
    if "data" in m:
        dirs = [ensure_farm(spec, farms, progress) for spec in m["data"]]
    cell_px = int(m.get("cell_px", 40))
    samples = train_plants.plant_samples(dirs, cell_px, int(m.get("captures", 6)), progress)
    prep = time.time() - t0
    width, context = int(m.get("width", 16)), bool(m.get("context", True))
    net, seconds = train_plants.train(samples, width, context, cell_px, int(m.get("steps", 1500)),
                                      int(m.get("batch", 16)), float(m.get("lr", 3e-3)), seed,
                                      log=out / "plants.log.json", recolour=float(m.get("recolour", 0.0)))  # fmt: skip
    torch.save({"kind": "plants", "conf": {"width": width, "context": context,
                "cell_px": cell_px, "rows": rows, "cols": cols},
                "state": net.state_dict()}, out / "plants.pt")  # fmt: skip
    return {"samples": len(samples), "prepare_seconds": round(prep, 1), "train_seconds": round(seconds, 1)}


def train_seed_count_model(m: dict, dirs: list[Path], rows: int, cols: int, seed: int, out: Path, farms: Path,
                           progress: bool) -> dict:  # fmt: skip
    """The seed counter, on the peaks of the run's seed detector (or of m["detector"], an ONNX file);
    `m["data"]` (farm specs, as `data.train`) replaces the shared training farms."""
    from . import seeds, train_seedcount

    t0 = time.time()
    if "data" in m:
        dirs = [ensure_farm(spec, farms, progress) for spec in m["data"]]
    cell_px, threshold = int(m.get("cell_px", 64)), float(m.get("candidate_threshold", 0.25))
    keep_single = float(m.get("keep_single", 0.3))
    detect = train_seedcount.detector(out, m.get("detector"))
    x, y, w = train_seedcount.count_samples(dirs, detect, cell_px, int(m.get("max_rafts", 500)), threshold,
                                            keep_single, seed, progress)  # fmt: skip
    prep = time.time() - t0
    width = int(m.get("width", 16))
    net, seconds = train_seedcount.train(x, y, w, width, int(m.get("steps", 4000)), int(m.get("batch", 128)),
                                         float(m.get("lr", 3e-3)), seed, log=out / "seed_count.log.json")  # fmt: skip
    conf = {"width": width, "max_count": seeds.MAX_COUNT, "crop": seeds.CROP, "cell_px": cell_px,
            "candidate_threshold": threshold, "pile_bias": float(m.get("pile_bias", 0.0)), "rows": rows,
            "cols": cols}  # fmt: skip
    torch.save({"kind": "seed_count", "conf": conf, "state": net.state_dict()}, out / "seed_count.pt")
    return {"samples": int(len(y)), "per_count": [int(c) for c in np.bincount(y, minlength=seeds.MAX_COUNT + 1)],
            "prepare_seconds": round(prep, 1), "train_seconds": round(seconds, 1)}  # fmt: skip


def train_matching_model(m: dict, dirs: list[Path], seed: int, out: Path, progress: bool = True) -> dict:
    from . import rafts, train_matching

    t0 = time.time()
    rs = train_matching.concat([rafts.load(d, captures=int(m.get("captures", 2))) for d in dirs])
    prep = time.time() - t0
    conf = train_matching.TrainConf(steps=int(m.get("steps", 1500)), batch=int(m.get("batch", 32)), seed=seed)
    seed_side, grow_side, seconds = train_matching.train(rs, conf, m.get("model"), log=out / "matching.log.json",
                                                         progress=progress)  # fmt: skip
    torch.save({"seed": seed_side.state_dict(), "grow": grow_side.state_dict(), "conf": seed_side.conf},
               out / "matching.pt")  # fmt: skip
    return {"pairs": int(len(rs.match)), "prepare_seconds": round(prep, 1), "train_seconds": round(seconds, 1)}


def train_ablation_heads(m: dict, dirs: list[Path], seed: int, out: Path) -> dict:
    """Ensembler heads for P in m['patches'] (F = 128) and F in m['dims'] (P = 22) on the frozen matching.pt."""
    from . import rafts, train_matching
    from .models.matching import Side

    ck = torch.load(out / "matching.pt", map_location="cpu", weights_only=False)
    seed_side, grow_side = Side(ck["conf"]), Side(ck["conf"])
    seed_side.load_state_dict(ck["seed"])
    grow_side.load_state_dict(ck["grow"])
    seed_side.eval(), grow_side.eval()
    t0 = time.time()
    rs = train_matching.concat([rafts.load(d, captures=int(m.get("captures", 2))) for d in dirs])
    feats = train_matching.raft_set_features(seed_side, grow_side, rs)
    heads = {}
    P0, F0 = ck["conf"]["patches"], max(ck["conf"]["dims"])
    variants = [(p, F0) for p in m.get("patches", [])] + [(P0, f) for f in m.get("dims", [])]
    for p, f in tqdm(variants, desc="ablation heads"):
        hs, hg = train_matching.train_heads(seed_side, grow_side, rs, p, f, int(m.get("steps", 400)), seed,
                                            features=feats)  # fmt: skip
        heads[f"P{p}_F{f}"] = {"patches": p, "dim": f, "seed": hs.state_dict(), "grow": hg.state_dict()}
    torch.save({"conf": ck["conf"], "heads": heads}, out / "ablation.pt")
    return {"variants": sorted(heads), "train_seconds": round(time.time() - t0, 1)}


def main(
    config_path: Path, out: Path, farms: Path, only: list[str] | None = None, progress: bool = True,
    argv: list[str] | None = None,
) -> dict:  # fmt: skip
    cfg = load_config(config_path)
    seed = int(cfg.get("seed", 0))
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    dirs = [ensure_farm(spec, farms, progress) for spec in cfg["data"]["train"]]
    if cfg["data"].get("held_out", False):
        check_held_out(dirs)
        # A network with farms of its own (plants, seed_count) keeps the promise too.
        for name, m in cfg["models"].items():
            if "data" in m and (only is None or name in only):
                check_held_out([ensure_farm(spec, farms, progress) for spec in m["data"]])
    first = Farm.open(dirs[0])
    rows, cols = first.rows, first.cols
    for d in dirs[1:]:
        f = Farm.open(d)
        if (f.rows, f.cols) != (rows, cols):
            raise DatasetError(f"{d}: grid {f.rows} x {f.cols}, but {dirs[0]} has {rows} x {cols}; "
                               "one run trains one grid")  # fmt: skip
    border = float(cfg["data"].get("border", 0.375))
    report = {
        "command": "nqr-train " + shlex.join(argv if argv is not None else sys.argv[1:]),
        "config": str(config_path), "config_text": Path(config_path).read_text(),
        "data": [str(d) for d in dirs], "data_specs": cfg["data"]["train"], "models": {},
    }  # fmt: skip
    if only and (out / "train.json").exists():  # a partial run keeps the other models' records
        report["models"] = json.loads((out / "train.json").read_text()).get("models", {})
    report["simulate_seconds"] = round(time.time() - t0, 1)
    for name, m in cfg["models"].items():
        if only and name not in only:
            continue
        print(f"training {name}", file=sys.stderr)
        if name == "matching":
            report["models"][name] = train_matching_model(m, dirs, seed, out, progress)
        elif name == "ablation":
            report["models"][name] = train_ablation_heads(m, dirs, seed, out)
        elif name == "seed_count":
            report["models"][name] = train_seed_count_model(m, dirs, rows, cols, seed, out, farms, progress)
        elif name == "plants":
            report["models"][name] = train_plant_model(m, dirs, rows, cols, seed, out, farms, progress)
        else:
            report["models"][name] = train_keypoint_model(name, m, dirs, rows, cols, border, seed, out, progress)
        (out / "train.json").write_text(json.dumps(report, indent=2) + "\n")
    report["total_seconds"] = round(time.time() - t0, 1)
    (out / "train.json").write_text(json.dumps(report, indent=2) + "\n")
    return report
