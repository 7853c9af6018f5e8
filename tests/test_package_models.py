"""`nqr-train package`: a model set as a .deb whose installed files are the set, which the
Rust pipeline loads, with the set's identity in its description; a damaged set is refused."""

import hashlib
import json
import shutil
import subprocess
from pathlib import Path

import pytest

from nqr_train.cli import main
from nqr_train.farmrun import PROFILE, binary
from nqr_train.protocol import model_id
from nqr_train.sim import config, farm

ROOT = Path(__file__).resolve().parents[1]
WILD = ROOT / "models-wild"


def test_the_package_installs_the_set_the_robots_load(tmp_path, capsys):
    assert main(["package", "--models", str(WILD), "--name", "wild", "--version", "1.0", "--out", str(tmp_path)]) == 0
    rep = json.loads(capsys.readouterr().out)
    deb = Path(rep["deb"])
    assert deb.name == "nqr-models-wild_1.0_all.deb"
    manifest = json.loads((WILD / "manifest.json").read_text())
    assert rep["model_id"] == model_id(manifest)
    desc = subprocess.run(["dpkg-deb", "-f", deb, "Description"], capture_output=True, text=True, check=True).stdout
    assert model_id(manifest) in desc and '"/usr/share/nqr/models-wild"' in desc
    root = tmp_path / "root"
    subprocess.run(["dpkg-deb", "-x", deb, root], check=True)
    installed = root / "usr/share/nqr/models-wild"
    names = sorted(p.name for p in installed.iterdir())
    assert names == sorted(["manifest.json", *(m["file"] for m in manifest["models"])])  # no checkpoints
    for m in manifest["models"]:
        assert hashlib.sha256((installed / m["file"]).read_bytes()).hexdigest() == m["sha256"]
    # The Rust pipeline loads the installed set (sha256 checked again there) and aligns with it.
    data = tmp_path / "farm"
    farm.generate(config.preset("paper", growers=1, seed=4, captures=1), data, workers=1, progress=False)
    out = subprocess.run([binary("nqr-tools", PROFILE), "align", "--data", data, "--models", installed, "--limit", "2"],
                         capture_output=True, text=True)  # fmt: skip
    assert out.returncode == 0, out.stderr
    # What Debian's checker says, where scripts/package installed it.
    if shutil.which("lintian") is None:
        pytest.skip("lintian not installed (scripts/package installs it): the package built and loads")
    lint = subprocess.run(["lintian", "--no-tag-display-limit", deb], capture_output=True, text=True).stdout
    bad = [line for line in lint.splitlines() if line[:2] in ("E:", "W:")]
    assert not bad, lint


def test_a_damaged_or_misnamed_set_is_refused(tmp_path, capsys):
    broken = tmp_path / "models"
    shutil.copytree(WILD, broken, ignore=shutil.ignore_patterns("checkpoints"))
    with open(broken / "vertex_G.onnx", "r+b") as f:
        f.truncate(100)
    args = ["package", "--models", str(broken), "--version", "1", "--out", str(tmp_path / "out")]
    assert main([*args, "--name", "mine"]) == 1
    assert "vertex_G.onnx: sha256 differs" in capsys.readouterr().err
    assert main([*args, "--name", "My Farm"]) == 1
    assert "--name 'My Farm'" in capsys.readouterr().err
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
