"""Export: ONNX files that ONNX Runtime runs like PyTorch, with metadata and a manifest."""

import json

import numpy as np
import onnx
import torch

from nqr_train import export
from nqr_train.models.matching import Side


def test_export_matches_pytorch_and_describes_itself(tmp_path):
    torch.manual_seed(0)
    seed, grow = Side(), Side()
    for side in (seed, grow):  # non-trivial BatchNorm statistics, as after training
        for m in side.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
    ck = tmp_path / "matching.pt"
    torch.save({"seed": seed.state_dict(), "grow": grow.state_dict(), "conf": seed.conf}, ck)
    out = tmp_path / "models"
    m = export.export(ck, out)
    assert m["parity"]["embedding_absolute"] < 1e-4 and m["parity"]["features_relative"] < 1e-4
    files = {e["file"] for e in m["models"]}
    assert files == {f"matching_{s}_{k}.onnx" for s in "SG" for k in ("patches", "ens16", "ens128")}
    for e in m["models"]:
        assert export.sha256(out / e["file"]) == e["sha256"]
        meta = {p.key: p.value for p in onnx.load(str(out / e["file"])).metadata_props}
        assert meta["model_version"] == export.MODEL_VERSION and meta["patches"] == "22"
    vec = np.load(out / "testvectors" / "matching.npz")
    assert vec["S_features"].shape == (1, 96, 64) and vec["G_ens16_embedding"].shape == (1, 16)
    assert json.loads((out / "manifest.json").read_text())["models"][0]["flops_per_call"] > 0
