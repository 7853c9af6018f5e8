"""Export the matching networks to ONNX for the robots, with metadata, a manifest and
parity test vectors (docs/models.md is the contract).

Per side (S = seeding, G = growing):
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

from . import locations
from .models.matching import Side

MODEL_VERSION = "matching-0.1"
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


def _export(module: nn.Module, example: torch.Tensor, path: Path, in_name: str, out_name: str, meta: dict) -> None:
    torch.onnx.export(
        module, (example,), str(path), input_names=[in_name], output_names=[out_name],
        dynamic_axes={in_name: {0: "batch"}, out_name: {0: "batch"}}, opset_version=OPSET, dynamo=False,
    )  # fmt: skip
    model = onnx.load(str(path))
    for k, v in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = k, json.dumps(v) if not isinstance(v, str) else v
    onnx.save(model, str(path))


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def export(checkpoint: Path, out: Path, rows: int = 8, cols: int = 12, provenance: dict | None = None) -> dict:
    """Write the ONNX files, test vectors and manifest.json to `out`; return the manifest."""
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
    for e in entries:
        e["sha256"] = sha256(out / e["file"])
    manifest = {
        "model_version": MODEL_VERSION,
        "models": entries,
        "testvectors": "testvectors/matching.npz",
        "parity": parity,
        **(provenance or {}),
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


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
