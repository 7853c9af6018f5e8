"""The Debian packages' parts agree with one another: the systemd unit, the default
configuration, the sysusers and tmpfiles entries and the package's assets (Cargo.toml,
[package.metadata.deb]) name the same paths and user. scripts/package builds and checks the
packages themselves."""

import re
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _unit(pkg: str) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in (ROOT / "deploy" / "debian" / f"{pkg}.service").read_text().splitlines():
        if "=" in line and not line.startswith("#"):
            k, v = line.split("=", 1)
            out.setdefault(k.strip(), []).append(v.strip())
    return out


def _installed(pkg: str) -> set[str]:
    """Absolute paths the package installs (a directory destination keeps the file name)."""
    meta = tomllib.loads((ROOT / "crates" / pkg / "Cargo.toml").read_text())["package"]["metadata"]["deb"]
    out = set()
    for src, dst, _mode in meta["assets"]:
        name = Path(src).name
        out.add("/" + (dst + name if dst.endswith("/") else dst))
    return out


@pytest.mark.parametrize("side", ["grower", "seeder"])
def test_unit_config_and_assets_agree(side):
    pkg = f"nqr-{side}"
    unit = _unit(pkg)
    files = _installed(pkg)
    env = dict(e.split("=", 1) for e in unit["Environment"])
    assert env["ORT_DYLIB_PATH"] in files, env["ORT_DYLIB_PATH"]
    assert env[f"NQR_{side.upper()}_CONFIG"] == f"/etc/nqr/{side}.toml" and f"/etc/nqr/{side}.toml" in files
    assert unit["ExecStart"][0].split()[0] == f"/usr/bin/{pkg}" and f"/usr/bin/{pkg}" in files
    cfg = tomllib.loads((ROOT / "deploy" / f"{side}.toml").read_text())
    assert f"{cfg['models']}/manifest.json" in files
    assert cfg["onnxruntime"] == env["ORT_DYLIB_PATH"]  # the CLI, outside the unit, finds it too
    # The service user exists (sysusers) and owns the state and camera directories (tmpfiles).
    user = unit["User"][0]
    sysusers = (ROOT / "deploy" / "debian" / f"{pkg}.sysusers").read_text()
    assert any(line.split()[:2] == ["u", user] for line in sysusers.splitlines() if line.strip()), sysusers
    dirs = {
        f[1]: f[4]
        for f in (line.split() for line in (ROOT / "deploy" / "debian" / f"{pkg}.tmpfile").read_text().splitlines())
        if f and f[0] == "d"
    }
    assert dirs.get(cfg["camera_dir"]) == user, dirs
    for rw in unit["ReadWritePaths"]:
        assert dirs.get(rw) == user, rw
    # The password the configuration names is the credential the unit loads.
    (cred,) = unit["LoadCredential"]
    assert cred.split(":", 1)[0] == cfg["network"]["password_file"], (cred, cfg["network"])
    for key in ("database", "status_file", "page_file"):
        if key in cfg:
            assert str(Path(cfg[key]).parent) in dirs, cfg[key]


@pytest.mark.parametrize("side", ["grower", "seeder"])
def test_units_are_hardened(side, tmp_path):
    """systemd's own reading of the unit: exposure 2.5 or less (10 is an unconfined root
    service; docs/deploy.md has the figure)."""
    exe = shutil.which("systemd-analyze")
    if exe is None:
        pytest.skip("systemd-analyze is not installed")
    unit = tmp_path / f"nqr-{side}.service"
    shutil.copy(ROOT / "deploy" / "debian" / unit.name, unit)
    out = subprocess.run(
        [exe, "security", "--offline=true", "--root=/", str(unit)], capture_output=True, text=True, check=True
    ).stdout
    level = re.search(r"Overall exposure level for \S+: ([0-9.]+)", out)
    assert level, out
    assert float(level.group(1)) <= 2.5, out
