"""Export: ONNX files that ONNX Runtime runs like PyTorch, with metadata and a manifest."""

import json

import numpy as np
import onnx
import torch

from nqr_train import export
from nqr_train.models.keypoints import KeypointNet
from nqr_train.models.matching import Side


def test_export_matches_pytorch_and_describes_itself(tmp_path):
    torch.manual_seed(0)
    seed, grow = Side(), Side()
    for side in (seed, grow):  # non-trivial BatchNorm statistics, as after training
        for m in side.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
    ck = tmp_path / "checkpoints"
    ck.mkdir()
    torch.save({"seed": seed.state_dict(), "grow": grow.state_dict(), "conf": seed.conf}, ck / "matching.pt")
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


def test_keypoint_export_and_grower_budget(tmp_path):
    torch.manual_seed(1)
    net = KeypointNet((12, 24, 48), 4)
    conf = {"widths": [12, 24, 48], "box_scale": 4, "heatmaps": 4, "rows": 8, "cols": 12, "border": 0.375}
    ck = tmp_path / "checkpoints"
    ck.mkdir()
    torch.save({"kind": "box", "conf": conf, "state": net.state_dict()}, ck / "box.pt")
    m = export.export(ck, tmp_path / "models")
    (e,) = m["models"]
    assert e["file"] == "box.onnx" and e["input_size"] == [320, 176] and m["parity"]["box_relative"] < 1e-4
    meta = {p.key: p.value for p in onnx.load(str(tmp_path / "models" / "box.onnx")).metadata_props}
    assert meta["kind"] == "box" and meta["heatmaps"] == "4"
    assert m["grower_flops_per_bench"] == e["flops_per_call"]  # only the box model exists here
    vec = np.load(tmp_path / "models" / "testvectors" / "keypoints.npz")
    assert vec["box_heatmaps"].shape == (1, 6, 88, 160)


def test_grower_budget_counts_ten_rafts_and_twenty_passes():
    entries = [{"file": f, "flops_per_call": n} for f, n in [
        ("box.onnx", 100), ("vertex_G.onnx", 10), ("matching_G_patches.onnx", 1000),
        ("matching_G_ens16.onnx", 1), ("matching_G_ens128.onnx", 2), ("vertex_S.onnx", 10**9),
    ]]  # fmt: skip
    assert export.grower_flops(entries)["total"] == 100 + 10 * 10 + 10 * 1000 + 100 * 1 + 100 * 2
