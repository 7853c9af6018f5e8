"""`nqr-train package`: a model set as a Debian package, to ship to every robot of a farm.

An adapted set (`nqr-train adapt --out models-farm`) reaches the robots as
`nqr-models-<name>_<version>_all.deb`, installing `/usr/share/nqr/models-<name>/`:
the networks manifest.json lists and manifest.json itself, each checked against
its sha256 first. No checkpoint, test vector or Rust build goes in. The robots'
configurations then name that directory (`models = ...`). The package's
description carries the set's identity, the one robots stamp on their messages
(docs/protocol.md, "Model identity"), so `apt show` says which set a robot has.
Built with Debian's own `dpkg-deb`.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import re
import shutil
import subprocess
import tempfile
from datetime import UTC, datetime
from pathlib import Path

from .dataset import DatasetError
from .protocol import model_id

NAME = re.compile(r"^[a-z0-9][a-z0-9+.-]{0,40}$")  # a Debian package name's characters
VERSION = re.compile(r"^[0-9][A-Za-z0-9.+~-]{0,40}$")
MAINTAINER = "N-QR developers <nqr@example.invalid>"


def files_of(models: Path) -> list[str]:
    """The files a robot needs of a model set, each checked against manifest.json."""
    from .evaluate import Models

    m = Models(models)
    for f in sorted(m.entries):
        m.verified(f)
    return ["manifest.json", *sorted(m.entries)]


def main(models: Path, name: str, version: str, out: Path, maintainer: str = MAINTAINER) -> dict:
    models, out = Path(models), Path(out)
    if not NAME.match(name):
        raise DatasetError(f"--name {name!r}: lowercase letters, digits and + . - (a Debian package name)")
    if not VERSION.match(version):
        raise DatasetError(f"--version {version!r}: starts with a digit; letters, digits and . + ~ - after")
    if shutil.which("dpkg-deb") is None:
        raise DatasetError("dpkg-deb not found: build packages on Debian (or install dpkg)")
    files = files_of(models)
    manifest = json.loads((models / "manifest.json").read_text())
    ident = model_id(manifest)
    pkg = f"nqr-models-{name}"
    dest = f"usr/share/nqr/models-{name}"
    out.mkdir(parents=True, exist_ok=True)
    deb = out / f"{pkg}_{version}_all.deb"
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "root"
        (root / dest).mkdir(parents=True)
        for f in files:
            (root / dest / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(models / f, root / dest / f)
        doc = root / "usr/share/doc" / pkg
        doc.mkdir(parents=True)
        (doc / "copyright").write_text(
            "Format: https://www.debian.org/doc/packaging-manuals/copyright-format/1.0/\n"
            f"Upstream-Name: {pkg}\n\nFiles: *\nCopyright: {datetime.now(UTC).year}, {maintainer}\n"
            "License: proprietary\n The farm's own model set, trained and adapted with N-QR.\n"
        )  # fmt: skip
        stamp = datetime.now(UTC).strftime("%a, %d %b %Y %H:%M:%S +0000")
        log = f"{pkg} ({version}) unstable; urgency=medium\n\n  * Model set {ident}.\n\n -- {maintainer}  {stamp}\n"
        with open(doc / "changelog.gz", "wb") as fh, gzip.GzipFile(fileobj=fh, mode="wb", mtime=0) as gz:
            gz.write(log.encode())
        (root / "DEBIAN").mkdir()
        sums = "".join(
            f"{hashlib.md5(p.read_bytes()).hexdigest()}  {p.relative_to(root)}\n"
            for p in sorted(root.rglob("*"))
            if p.is_file() and "DEBIAN" not in p.relative_to(root).parts
        )
        (root / "DEBIAN" / "md5sums").write_text(sums)
        size_kb = sum(p.stat().st_size for p in root.rglob("*") if p.is_file()) // 1024 + 1
        (root / "DEBIAN" / "control").write_text(
            f"Package: {pkg}\nVersion: {version}\nArchitecture: all\nMaintainer: {maintainer}\n"
            f"Installed-Size: {size_kb}\nSection: misc\nPriority: optional\n"
            f"Description: N-QR model set {name} ({ident})\n"
            f" The networks of one N-QR model set, identity {ident}.\n"
            " Robots on another set are refused by the seeder. On every robot, set\n"
            f" models = \"/{dest}\"\n"
            " in /etc/nqr/grower.toml and /etc/nqr/seeder.toml, then restart\n"
            " nqr-grower and nqr-seeder.\n"
        )  # fmt: skip
        for p in root.rglob("*"):
            p.chmod(0o755 if p.is_dir() else 0o644)
        r = subprocess.run(["dpkg-deb", "--root-owner-group", "-Zxz", "--build", str(root), str(deb)],
                           capture_output=True, text=True)  # fmt: skip
        if r.returncode != 0:
            raise DatasetError(f"dpkg-deb: {r.stderr.strip()}")
    return {"deb": str(deb), "package": pkg, "version": version, "model_id": ident, "installs": f"/{dest}",
            "files": len(files), "bytes": deb.stat().st_size}  # fmt: skip
