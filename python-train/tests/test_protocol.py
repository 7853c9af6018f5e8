"""The Python writer and reader of docs/protocol.md agree (the Rust daemons read what
the writer makes in tests/test_farm_over_zenoh.py and scripts/bench-grower-requests)."""

import copy
import json
from pathlib import Path

from nqr_train import protocol


def test_requests_and_announcements_read_back_as_written():
    r = protocol.decode(protocol.encode_request("m", "S00", "G007", [(4, 3, 11, 128)]))
    assert (r["kind"], r["seeder"], r["grower"], r["format"]) == ("request", "S00", "G007", "int8")
    assert r["wanted"] == [{"slot": 4, "capture": 3, "pass": 11, "floats": 128}]
    a = protocol.decode(protocol.encode_announce("m", "G007", 3, 1_765_000_000_000, [(4, 0.5, 612.5, 301.0)]))
    assert (a["grower"], a["capture"], a["captured_ms"]) == ("G007", 3, 1_765_000_000_000)
    assert a["rafts"] == [{"slot": 4, "score": 0.5, "centre": [612.5, 301.0]}]


def test_the_model_id_follows_the_matching_networks_only():
    root = Path(__file__).resolve().parents[2]
    manifest = json.loads((root / "models" / "manifest.json").read_text())
    mid = protocol.model_id(manifest)
    assert mid.startswith(manifest["model_version"] + "+") and len(mid.split("+")[1]) == 12

    def with_sha(file: str) -> dict:
        m = copy.deepcopy(manifest)
        next(e for e in m["models"] if e["file"] == file)["sha256"] = "0" * 64
        return m

    assert protocol.model_id(with_sha("box.onnx")) == mid
    assert protocol.model_id(with_sha("matching_S_ens128.onnx")) != mid
