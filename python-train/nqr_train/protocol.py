"""A decoder of the N-QR wire protocol written from docs/protocol.md alone.

It exists to prove the document is enough for a client in another language
(tests/test_farm_over_zenoh.py decodes what the Rust daemons publish with it), and for
Python tools that listen to a farm.
"""

from __future__ import annotations

import hashlib
import struct

KINDS = {1: "announce", 2: "codes", 3: "request", 4: "decision", 5: "growth"}
FORMATS = {0: ("f32", 4), 1: ("f16", 2), 2: ("int8", 1)}


# The networks whose weights make the codes (docs/protocol.md, "Model identity").
CODE_FILES = [f"matching_{side}_{net}.onnx" for side in "SG" for net in ("patches", "ens16", "ens128")]


class WireError(ValueError):
    pass


def model_id(manifest: dict) -> str:
    """The model identity robots stamp on their messages, from a manifest.json's contents."""
    sha = {m["file"]: m["sha256"] for m in manifest["models"]}
    h = hashlib.sha256("".join(sha[f] + "\n" for f in CODE_FILES).encode()).hexdigest()
    return f"{manifest['model_version']}+{h[:12]}"


class _Reader:
    def __init__(self, b: bytes):
        self.b, self.at = b, 0

    def take(self, n: int) -> bytes:
        if self.at + n > len(self.b):
            raise WireError(f"message ends early (at byte {self.at})")
        s = self.b[self.at : self.at + n]
        self.at += n
        return s

    def fmt(self, f: str):
        return struct.unpack("<" + f, self.take(struct.calcsize("<" + f)))[0]

    def str(self) -> str:
        return self.take(self.fmt("B")).decode("utf-8")

    def code_id(self) -> dict:
        return {"slot": self.fmt("B"), "capture": self.fmt("I"), "pass": self.fmt("H"), "floats": self.fmt("H")}


def _floats(raw: bytes, fmt: int) -> list[float]:
    if fmt == 0:
        return list(struct.unpack(f"<{len(raw) // 4}f", raw))
    if fmt == 1:
        return list(struct.unpack(f"<{len(raw) // 2}e", raw))
    return [v / 127 for v in struct.unpack(f"<{len(raw)}b", raw)]


def decode(b: bytes) -> dict:
    r = _Reader(bytes(b))
    if r.take(3) != b"NQR":
        raise WireError("bad magic")
    version, kind, fmt = r.fmt("B"), r.fmt("B"), r.fmt("B")
    r.take(2)
    if version != 1:
        raise WireError(f"protocol version {version}")
    if kind not in KINDS:
        raise WireError(f"unknown kind {kind}")
    out: dict = {"kind": KINDS[kind], "model": r.str()}
    if kind == 1:
        out.update(grower=r.str(), capture=r.fmt("I"), captured_ms=r.fmt("q"))
        out["rafts"] = [
            {"slot": r.fmt("B"), "score": r.fmt("f"), "centre": [r.fmt("f"), r.fmt("f")]} for _ in range(r.fmt("B"))
        ]
    elif kind == 2:
        name, size = FORMATS[fmt]
        out.update(format=name, grower=r.str(), codes=[])
        for _ in range(r.fmt("H")):
            cid = r.code_id()
            out["codes"].append({**cid, "code": _floats(r.take(cid["floats"] * size), fmt)})
    elif kind == 3:
        out.update(format=FORMATS[fmt][0], seeder=r.str(), grower=r.str())
        out["wanted"] = [r.code_id() for _ in range(r.fmt("H"))]
    elif kind == 5:
        out.update(grower=r.str(), slot=r.fmt("B"), capture=r.fmt("I"), captured_ms=r.fmt("q"))
        out["shares"] = [b / 255 for b in r.take(r.fmt("H"))]
    else:
        out.update(seeder=r.str(), raft=r.str(), seeded_ms=r.fmt("q"), decided_ms=r.fmt("q"))
        if r.fmt("B"):
            out["match"] = {
                "grower": r.str(), "slot": r.fmt("B"), "capture": r.fmt("I"), "turned": bool(r.fmt("B")),
                "distance": r.fmt("f"), "margin": r.fmt("f"), "passes": r.fmt("H"),
            }  # fmt: skip
        else:
            out["match"] = None
    if r.at != len(r.b):
        raise WireError(f"{len(r.b) - r.at} bytes left over")
    return out


# ---- writing: the two messages Python tools and tests send (Request, Announce) ----------


def _text(x: str) -> bytes:
    b = x.encode()
    return bytes([len(b)]) + b


def _header(kind: int, fmt: int, model: str) -> bytes:
    return b"NQR" + bytes([1, kind, fmt, 0, 0]) + _text(model)


def encode_request(
    model: str, seeder: str, grower: str, wanted: list[tuple[int, int, int, int]], fmt: int = 2
) -> bytes:
    """A Request for (slot, capture, pass, floats) codes, in code format `fmt` (2: int8)."""
    body = _text(seeder) + _text(grower) + struct.pack("<H", len(wanted))
    return _header(3, fmt, model) + body + b"".join(struct.pack("<BIHH", *w) for w in wanted)


def encode_announce(
    model: str, grower: str, capture: int, captured_ms: int, rafts: list[tuple[int, float, float, float]]
) -> bytes:
    """An Announce of (slot, score, centre x, centre y) rafts."""
    body = _text(grower) + struct.pack("<Iq", capture, captured_ms) + bytes([len(rafts)])
    return _header(1, 0, model) + body + b"".join(struct.pack("<Bfff", *r) for r in rafts)
