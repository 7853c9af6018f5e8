"""Export the trained networks to ONNX for the robots, with metadata, a manifest and
parity test vectors (docs/models.md is the contract).

Keypoint networks (`box`, `vertex_S`, `vertex_G`, `seeds`): `<name>.onnx`, image
[B, H, W, 3] float32 BGR 0..255 -> `heatmaps` [B, C, H/2, W/2] (H, W multiples of 8).

Plant-pixel network: `plants.onnx`, a normalized grow raft [B, H, W, 3] -> `plant`
logits [B, 1, H/2, W/2] (growth measurement, nqr_vision::growth).

Matching networks, per side (S = seeding, G = growing):
- `matching_<side>_patches.onnx`: the raft's normalized image -> the feature of every
  cell (standardization and cell cutting are inside the graph, so a robot runs it
  once per raft);
- `matching_<side>_ens<F>.onnx`: the P features of one pass -> the L2-normalized
  embedding of F floats.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import nn

from . import align, locations
from .models.keypoints import STRIDE, KeypointNet, SeedCounter
from .models.matching import Side
from .models.plants import STRIDE as PLANT_STRIDE
from .models.plants import PlantNet

MODEL_VERSION = "nqr-0.2"
OPSET = 18
SIDES = {"S": "seed", "G": "grow"}


class RaftPatches(nn.Module):
    """raft [B x H x W x 3] float32 BGR in 0..255 -> features [B x cells x D]."""

    def __init__(self, side: Side, rows: int, cols: int):
        super().__init__()
        self.side, self.rows, self.cols = side, rows, cols

    def forward(self, raft):
        return self.side.raft_features(raft, self.rows, self.cols)


class Ensemble(nn.Module):
    def __init__(self, side: Side, dim: int):
        super().__init__()
        self.side, self.dim = side, dim

    def forward(self, features):
        return self.side.embed(features, self.dim)


def count_flops(module: nn.Module, *inputs) -> int:
    """Multiply-adds x 2 of every convolution and linear layer in one call."""
    total = 0

    def conv(m, i, o):
        nonlocal total
        k = m.kernel_size[0] * m.kernel_size[1] * (m.in_channels // m.groups)
        total += 2 * o.numel() * k

    def lin(m, i, o):
        nonlocal total
        total += 2 * o.numel() * m.in_features

    hooks = []
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            hooks.append(m.register_forward_hook(conv))
        elif isinstance(m, nn.Linear):
            hooks.append(m.register_forward_hook(lin))
    with torch.no_grad():
        module(*inputs)
    for h in hooks:
        h.remove()
    return total


def _export(
    module: nn.Module, example: torch.Tensor, path: Path, in_name: str, out_name: str, meta: dict,
    spatial: bool = False,
) -> None:  # fmt: skip
    axes = {in_name: {0: "batch"}, out_name: {0: "batch"}}
    if spatial:  # fully convolutional: any H, W (multiples of 8)
        axes = {in_name: {0: "batch", 1: "height", 2: "width"}, out_name: {0: "batch", 2: "out_height", 3: "out_width"}}
    torch.onnx.export(
        module, (example,), str(path), input_names=[in_name], output_names=[out_name],
        dynamic_axes=axes, opset_version=OPSET, dynamo=False,
    )  # fmt: skip
    model = onnx.load(str(path))
    for k, v in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = k, json.dumps(v) if not isinstance(v, str) else v
    onnx.save(model, str(path))


def _parity(module: nn.Module, x: torch.Tensor, path: Path, in_name: str, out_name: str) -> tuple[np.ndarray, float]:
    """PyTorch's output on `x` and ONNX Runtime's largest difference from it, relative to
    its largest magnitude (at least 1); fails the export beyond 1e-4."""
    with torch.no_grad():
        ref = module(x).numpy()
    s = ort.InferenceSession(str(path), _ort_options(), providers=["CPUExecutionProvider"])
    got = s.run([out_name], {in_name: x.numpy()})[0]
    rel = float(np.abs(got - ref).max() / max(1.0, np.abs(ref).max()))
    if rel > 1e-4:
        raise AssertionError(f"{path.name}: ONNX Runtime differs from PyTorch by {rel:.2e} of the output scale")
    return ref, rel


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def export_matching(checkpoint: Path, out: Path, rows: int = 8, cols: int = 12) -> tuple[list[dict], dict]:
    """The matching networks' ONNX files and test vectors; returns (manifest entries, parity)."""
    ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
    out.mkdir(parents=True, exist_ok=True)
    (out / "testvectors").mkdir(exist_ok=True)
    entries, vectors = [], {}
    rng = np.random.default_rng(0)
    for tag, key in SIDES.items():
        side = Side(ck["conf"])
        side.load_state_dict(ck[key])
        side.eval()
        conf = side.conf
        px, P = conf["patch_px"], conf["patches"]
        common = {
            "model_version": MODEL_VERSION, "side": tag, "patch_px": px, "patches": P,
            "grid_rows": rows, "grid_cols": cols, "protocol_seed": locations.PROTOCOL_SEED, "opset": OPSET,
        }  # fmt: skip
        # Patch model: a whole normalized raft in, one feature per cell out.
        patches = RaftPatches(side, rows, cols).eval()
        raft = torch.from_numpy(rng.uniform(0, 255, (1, rows * px, cols * px, 3)).astype(np.float32))
        name = f"matching_{tag}_patches.onnx"
        meta = {**common, "input": "raft [B, rows*patch_px, cols*patch_px, 3] float32 BGR 0..255",
                "output": "features [B, rows*cols, patch_dim] float32",
                "normalization": "per raft and channel: (x - mean) / (std + 1)"}  # fmt: skip
        _export(patches, raft, out / name, "raft", "features", meta)
        with torch.no_grad():
            feats = patches(raft)
        entries.append({"file": name, "flops_per_call": count_flops(patches, raft), **meta})
        vectors[f"{tag}_raft"], vectors[f"{tag}_features"] = raft.numpy(), feats.numpy()
        loc = locations.pass_locations(0, rows * cols, P)
        for f in conf["dims"]:
            ens = Ensemble(side, f).eval()
            x = feats[:, loc]
            name = f"matching_{tag}_ens{f}.onnx"
            meta = {**common, "dim": f, "input": f"features [B, {P}, patch_dim] float32, pass locations ascending",
                    "output": f"embedding [B, {f}] float32, unit L2 norm"}  # fmt: skip
            _export(ens, x, out / name, "features", "embedding", meta)
            with torch.no_grad():
                vectors[f"{tag}_ens{f}_embedding"] = ens(x).numpy()
            entries.append({"file": name, "flops_per_call": count_flops(ens, x), **meta})
    vectors["pass0_locations"] = np.array(loc)
    parity = check_parity(out, vectors)
    np.savez(out / "testvectors" / "matching.npz", **vectors)
    return entries, parity


class KeypointModel(nn.Module):
    def __init__(self, net: KeypointNet):
        super().__init__()
        self.net = net

    def forward(self, image):
        return self.net(image)


# What each keypoint model's channels mean, and the input it expects (docs/models.md).
KEYPOINT_DOCS = {
    "box": ("undistorted image downscaled by box_scale (box_scale 4: bench 320x176, seeding 240x176)",
            "0-3 raft-corner heatmap logits by image position (TL, TR, BR, BL), 4-5 sub-pixel offset (x, y)"),
    "vertex_S": ("seeding raft crop: raft frame [-1, cols+1] x [-1, rows+1] at crop_ppc px per cell",
                 "0 grid-vertex logit, 1-2 sub-pixel offset (x, y)"),
    "vertex_G": ("grow raft crop: raft frame [-1, cols+1] x [-1, rows+1] at crop_ppc px per cell",
                 "0 grid-vertex logit, 1-2 sub-pixel offset (x, y)"),
    "seeds": ("normalized seeding raft at cell_px px per cell (or any window of it)",
              "0 seed logit, 1-2 sub-pixel offset (x, y)"),
}  # fmt: skip


def keypoint_input_size(kind: str, conf: dict, rows: int, cols: int) -> tuple[int, int]:
    """(width, height) of the input the model sees on a grower bench image / a seeding raft."""
    if kind == "box":
        return align.box_input_size(1280, 720, int(conf.get("box_scale", 5)))
    if kind.startswith("vertex"):
        return align.CropGeometry(rows, cols, int(conf["crop_ppc"])).size
    return cols * int(conf.get("cell_px", 64)), rows * int(conf.get("cell_px", 64))


def export_keypoints(checkpoint: Path, out: Path) -> tuple[dict, dict, float]:
    """One keypoint model's ONNX file; returns (manifest entry, test vectors, parity relative error)."""
    ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
    kind, conf = ck["kind"], ck["conf"]
    density = bool(conf.get("density", False))
    net = KeypointNet(tuple(conf["widths"]), conf["heatmaps"], density)
    net.load_state_dict(ck["state"])
    model = KeypointModel(net).eval()
    w, h = keypoint_input_size(kind, conf, conf["rows"], conf["cols"])
    rng = np.random.default_rng(1)
    tw, th = (128, 128) if kind == "seeds" else (w, h)  # a window keeps the seed test vector small
    image = torch.from_numpy(rng.integers(0, 256, (1, th, tw, 3)).astype(np.float32))
    inp, outp = KEYPOINT_DOCS[kind]
    if density:
        outp += f", {conf['heatmaps'] + 2} seeds per output pixel (the sum around a peak counts its seeds)"
    meta = {
        "model_version": MODEL_VERSION, "kind": kind, "stride": STRIDE, "opset": OPSET,
        "grid_rows": conf["rows"], "grid_cols": conf["cols"], "border": conf["border"],
        "heatmaps": conf["heatmaps"], "widths": list(conf["widths"]),
        "input": f"image [B, H, W, 3] float32 BGR 0..255, H and W multiples of 8: {inp}",
        "output": f"heatmaps [B, C, H/2, W/2] float32: {outp}",
        "normalization": "inside the graph, per image and channel: (x - mean) / (std + 1)",
        **{k: conf[k] for k in ("box_scale", "crop_ppc", "cell_px", "density") if k in conf},
    }  # fmt: skip
    name = f"{kind}.onnx"
    _export(model, image, out / name, "image", "heatmaps", meta, spatial=True)
    ref, rel = _parity(model, image, out / name, "image", "heatmaps")
    flops = count_flops(model, torch.zeros(1, h, w, 3))
    entry = {"file": name, "flops_per_call": flops, "input_size": [w, h], **meta}
    return entry, {f"{kind}_image": image.numpy(), f"{kind}_heatmaps": ref}, rel


def export_plants(checkpoint: Path, out: Path) -> tuple[dict, dict, float]:
    """The plant-pixel network's ONNX file; returns (manifest entry, test vectors, parity relative error)."""
    ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
    conf = ck["conf"]
    net = PlantNet(int(conf["width"]), bool(conf.get("context", True)))
    net.load_state_dict(ck["state"])
    net.eval()
    px, rows, cols = int(conf["cell_px"]), int(conf["rows"]), int(conf["cols"])
    rng = np.random.default_rng(2)
    image = torch.from_numpy(rng.integers(0, 256, (1, 2 * px, 2 * px, 3)).astype(np.float32))
    meta = {
        "model_version": MODEL_VERSION, "kind": "plants", "stride": PLANT_STRIDE, "opset": OPSET,
        "grid_rows": rows, "grid_cols": cols, "cell_px": px, "width": int(conf["width"]),
        "context": bool(conf.get("context", True)),
        "input": f"raft [B, H, W, 3] float32 BGR 0..255, H and W even: normalized grow raft at {px} px per cell",
        "output": "plant [B, 1, H/2, W/2] float32: plant-pixel logit (a sigmoid gives the probability)",
        "normalization": "inside the graph: x / 255 - 0.5 (no per-image standardization: colour is the cue)",
    }  # fmt: skip
    _export(net, image, out / "plants.onnx", "raft", "plant", meta, spatial=True)
    ref, rel = _parity(net, image, out / "plants.onnx", "raft", "plant")
    w, h = cols * px, rows * px
    entry = {"file": "plants.onnx", "flops_per_call": count_flops(net, torch.zeros(1, h, w, 3)),
             "input_size": [w, h], **meta}  # fmt: skip
    return entry, {"plants_raft": image.numpy(), "plants_plant": ref}, rel


def export_seed_count(checkpoint: Path, out: Path) -> tuple[dict, dict, float]:
    """The seed counter's ONNX file; returns (manifest entry, test vectors, parity relative error)."""
    ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
    conf = ck["conf"]
    net = SeedCounter(int(conf["width"]), int(conf["max_count"]))
    net.load_state_dict(ck["state"])
    net.eval()
    c = int(conf["crop"])
    rng = np.random.default_rng(3)
    crops = np.concatenate([rng.integers(0, 256, (3, c, c, 3)), rng.uniform(0, 1, (3, c, c, 2))], -1)
    crops = torch.from_numpy(crops.astype(np.float32))
    meta = {
        "model_version": MODEL_VERSION, "kind": "seed_count", "opset": OPSET,
        "grid_rows": conf["rows"], "grid_cols": conf["cols"], "cell_px": conf["cell_px"],
        "crop": c, "max_count": int(conf["max_count"]), "width": int(conf["width"]),
        "candidate_threshold": float(conf["candidate_threshold"]), "pile_bias": float(conf.get("pile_bias", 0.0)),
        "input": f"crops [N, {c}, {c}, 5] float32 around candidate seed peaks (nqr_train.seeds.crops): "
                 "BGR 0..255, the seed detector's seed probability and density",
        "output": f"counts [N, {int(conf['max_count']) + 1}] float32: logits of 0..{conf['max_count']} seeds",
        "normalization": "inside the graph, BGR per crop and channel: (x - mean) / (std + 1)",
    }  # fmt: skip
    _export(net, crops, out / "seed_count.onnx", "crops", "counts", meta)
    ref, rel = _parity(net, crops, out / "seed_count.onnx", "crops", "counts")
    entry = {"file": "seed_count.onnx", "flops_per_call": count_flops(net, crops[:1]), "input_size": [c, c], **meta}
    return entry, {"seed_count_crops": crops.numpy(), "seed_count_counts": ref}, rel


def grower_flops(entries: list[dict], rafts: int = 10, passes: tuple[int, int] = (10, 10)) -> dict:
    """FLOPs a grower spends on one bench image: box, and per raft vertices, every cell, 20 passes."""
    f = {e["file"]: e["flops_per_call"] for e in entries}
    parts = {
        "box.onnx": f.get("box.onnx", 0),
        "vertex_G.onnx": rafts * f.get("vertex_G.onnx", 0),
        "matching_G_patches.onnx": rafts * f.get("matching_G_patches.onnx", 0),
        "matching_G_ens16.onnx": rafts * passes[0] * f.get("matching_G_ens16.onnx", 0),
        "matching_G_ens128.onnx": rafts * passes[1] * f.get("matching_G_ens128.onnx", 0),
    }
    return {"rafts": rafts, "passes": list(passes), "parts": parts, "total": sum(parts.values())}


def export(checkpoints: Path, out: Path, provenance: dict | None = None, merge: bool = False) -> dict:
    """Export every checkpoint in `checkpoints` (<model>.pt from `nqr-train train`) to `out`.

    Writes the ONNX files, `testvectors/*.npz` and `manifest.json`; returns the manifest.
    With `merge`, the models of `out`'s manifest that `checkpoints` has no checkpoint for
    stay, with their test vectors and provenance, and this export's provenance is
    added to the manifest's `updates` (retraining one network of a shipped set), in
    place of earlier updates of the same files.
    """
    checkpoints, out = Path(checkpoints), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "testvectors").mkdir(exist_ok=True)
    entries, parity, kp_vectors = [], {}, {}
    for kind in ("box", "vertex_S", "vertex_G", "seeds"):
        if (checkpoints / f"{kind}.pt").exists():
            e, v, rel = export_keypoints(checkpoints / f"{kind}.pt", out)
            entries.append(e)
            kp_vectors.update(v)
            parity[f"{kind}_relative"] = rel
    if (checkpoints / "seed_count.pt").exists():
        e, v, rel = export_seed_count(checkpoints / "seed_count.pt", out)
        entries.append(e)
        kp_vectors.update(v)
        parity["seed_count_relative"] = rel
    if (checkpoints / "plants.pt").exists():
        e, v, rel = export_plants(checkpoints / "plants.pt", out)
        entries.append(e)
        kp_vectors.update(v)
        parity["plants_relative"] = rel
    old = _old_manifest(out) if merge else None
    kp_path = out / "testvectors" / "keypoints.npz"
    if old and kp_path.exists():  # the kept models' vectors stay
        with np.load(kp_path) as z:
            kp_vectors = {**{k: z[k] for k in z.files}, **kp_vectors}
    if kp_vectors:
        np.savez_compressed(kp_path, **kp_vectors)
    if (checkpoints / "matching.pt").exists():
        e, p = export_matching(checkpoints / "matching.pt", out)
        entries += e
        parity.update(p)
    if not entries:
        raise FileNotFoundError(
            f"{checkpoints}: no box/vertex_S/vertex_G/seeds/seed_count/plants/matching .pt checkpoints"
        )
    for e in entries:
        e["sha256"] = sha256(out / e["file"])
    if old:
        new = {e["file"] for e in entries}
        entries = [e for e in old["models"] if e["file"] not in new] + entries
        parity = {**old.get("parity", {}), **parity}
        update = {"files": sorted(new), **(provenance or {})}
        provenance = {k: old[k] for k in ("checkpoints", "training") if k in old}
        # an earlier update whose files this one replaces is history no longer shipped
        provenance["updates"] = [u for u in old.get("updates", []) if not set(u["files"]) <= new] + [update]
    budget = grower_flops(entries)
    manifest = {
        "model_version": MODEL_VERSION,
        "models": entries,
        "grower_flops_per_bench": budget["total"],
        "grower_flops_breakdown": budget,
        "testvectors": sorted(str(p.relative_to(out)) for p in (out / "testvectors").glob("*.npz")),
        "parity": parity,
        **(provenance or {}),
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def _old_manifest(out: Path) -> dict | None:
    path = out / "manifest.json"
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not a manifest ({e}); export without --merge") from None


def _ort_options() -> ort.SessionOptions:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    return opts


def check_parity(out: Path, vectors: dict, tol: float = 1e-4) -> dict:
    """Run every exported file in ONNX Runtime on the test inputs; fail past `tol`.

    Embeddings (what robots send) must agree to `tol` absolutely. Patch features are
    unnormalized (up to ~100 on seeding rafts) and ONNX Runtime's optimized float32
    reductions and convolutions differ from PyTorch's by ~5e-5 of their scale
    (measured: 4.5e-3 at a largest value of 124), so they must agree to `tol` relative
    to their largest magnitude.
    """
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    worst = {"features_relative": 0.0, "embedding_absolute": 0.0}
    for tag in SIDES:
        s = ort.InferenceSession(str(out / f"matching_{tag}_patches.onnx"), opts, providers=["CPUExecutionProvider"])
        ref = vectors[f"{tag}_features"]
        got = s.run(["features"], {"raft": vectors[f"{tag}_raft"]})[0]
        rel = float(np.abs(got - ref).max() / max(1.0, np.abs(ref).max()))
        worst["features_relative"] = max(worst["features_relative"], rel)
        loc = vectors["pass0_locations"]
        for key in [k for k in vectors if k.startswith(f"{tag}_ens")]:
            f = key.split("_")[1]
            s = ort.InferenceSession(str(out / f"matching_{tag}_{f}.onnx"), opts, providers=["CPUExecutionProvider"])
            emb = s.run(["embedding"], {"features": ref[:, loc]})[0]
            worst["embedding_absolute"] = max(worst["embedding_absolute"], float(np.abs(emb - vectors[key]).max()))
    if max(worst.values()) > tol:
        raise AssertionError(f"ONNX Runtime differs from PyTorch: {worst} (tolerance {tol:.0e})")
    return worst
