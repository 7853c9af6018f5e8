"""`nqr-train label`: label a farm's images in a browser, a handful at a time.

For each raft, the person clicks the four outer corners of its grid: the wall
crossings at the grid's corners, in any order. The inner vertices follow by one
homography in the undistorted image (a raft is flat), put back through the camera's
lens, and the foam outline follows from the border. So four clicks label a raft's
(rows+1)(cols+1) vertices. A model set, when given, proposes the rafts it finds,
to be corrected rather than clicked.

Labels go to `labels/seeding.jsonl` and `labels/growing.jsonl` in docs/dataset.md's
format. Each image's line is replaced when it is labelled again, and the file is
rewritten whole, so an interrupted save loses nothing. The server listens on
127.0.0.1 unless told otherwise and serves only the farm's own images.
"""

from __future__ import annotations

import json
import math
import os
import threading
from dataclasses import dataclass, field
from datetime import datetime
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, unquote, urlparse

import numpy as np

from . import align
from .dataset import DatasetError, Farm

PAGE = Path(__file__).with_name("label.html")
MAX_BODY = 1 << 20  # a save is a few kilobytes; anything larger is not ours


class LabelError(ValueError):
    """A request the labeller cannot honour; the message says why."""


def grid_from_corners(
    lens: align.Lens, clicked: np.ndarray, rows: int, cols: int, border: float
) -> tuple[np.ndarray, np.ndarray]:
    """The four outer grid corners (raw pixels, any order) -> every grid vertex and the
    raft's four outline corners (raw pixels, raft order: docs/dataset.md)."""
    pts = np.asarray(clicked, np.float64)
    if pts.shape != (4, 2) or not np.isfinite(pts).all():
        raise LabelError("a raft needs four corners, each [x, y]")
    und = align.raft_order(align.image_order(lens.undistort_points(pts)))
    if not _convex(und):
        raise LabelError("the four corners do not make a convex quadrilateral")
    uv = np.array([[0, 0], [cols, 0], [cols, rows], [0, rows]], np.float64)
    try:
        H = align.fit_grid(uv, und)
    except ValueError as e:
        raise LabelError(str(e)) from None
    vertices = lens.distort_points(align.apply_h(H, align.grid_points(rows, cols)))
    corners = lens.distort_points(align.apply_h(H, align.outline(rows, cols, border)))
    return vertices, corners


def _convex(q: np.ndarray) -> bool:
    """Whether four points in order make a convex quadrilateral of some area."""

    def cross(a, b):
        return float(a[0] * b[1] - a[1] * b[0])

    z = [cross(q[(i + 1) % 4] - q[i], q[(i + 2) % 4] - q[(i + 1) % 4]) for i in range(4)]
    scale = float(np.linalg.norm(q[2] - q[0]) * np.linalg.norm(q[3] - q[1]))
    return scale > 0 and (all(v > 1e-3 * scale for v in z) or all(v < -1e-3 * scale for v in z))


def outer_corners(vertices: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """A labelled raft's four outer grid vertices (what the person clicks), raft order."""
    v = np.asarray(vertices, np.float64).reshape(rows + 1, cols + 1, 2)
    return np.array([v[0, 0], v[0, cols], v[rows, cols], v[rows, 0]])


def reading_order(outlines: list[np.ndarray]) -> list[int]:
    """Rafts in reading order by their centres: rows top to bottom (a raft whose centre
    lies within half a raft's height of a row's first is in that row), each left to right.
    The slots a bench's proposals start with; the person corrects them where the bench
    counts otherwise."""
    if not outlines:
        return []
    centre = np.array([o.mean(0) for o in outlines])
    height = np.array([np.ptp(o[:, 1]) for o in outlines])
    out: list[int] = []
    left = sorted(range(len(outlines)), key=lambda i: centre[i, 1])
    while left:
        top = left[0]
        row = [i for i in left if centre[i, 1] - centre[top, 1] <= 0.5 * height[top]]
        out += sorted(row, key=lambda i: centre[i, 0])
        left = [i for i in left if i not in row]
    return out


@dataclass
class Image:
    image: str
    robot: str
    side: str  # "S" seeding, "G" bench
    time: str
    capture: int  # index in the robot's series (0 = first)
    slots: int  # rafts the image may hold: 1 for a seeder, the bench's slots for a grower


@dataclass
class Labeller:
    """A farm's images and labels, and the rules for writing them."""

    farm: Farm
    border: float
    models: object | None = None  # evaluate.Models, to propose rafts
    images: dict[str, Image] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self):
        roles = {r["name"]: r for r in self.farm.meta["robots"]}
        bench = self.farm.meta.get("bench", {})
        per_bench = int(bench.get("rows", 1)) * int(bench.get("cols", 1))
        seen: dict[str, int] = {}

        def when(c: dict) -> datetime:  # ISO 8601 (docs/dataset.md); as strings, "00.5Z" < "00Z"
            try:
                return datetime.fromisoformat(c["time"].replace("Z", "+00:00"))
            except (KeyError, AttributeError, ValueError):
                raise DatasetError(f"{self.farm.root / 'farm.json'}: capture {c.get('image')}: "
                                   f"time {c.get('time')!r} is not ISO 8601") from None  # fmt: skip

        for c in sorted(self.farm.meta["captures"], key=lambda c: (c["robot"], when(c))):
            robot = roles.get(c["robot"])
            if robot is None:
                raise DatasetError(f"{self.farm.root / 'farm.json'}: capture {c['image']} names no robot")
            side = "S" if robot["role"] == "seeder" else "G"
            n = seen.get(c["robot"], 0)
            seen[c["robot"]] = n + 1
            slots = 1 if side == "S" else int(robot.get("slots", per_bench))
            self.images[c["image"]] = Image(c["image"], c["robot"], side, c["time"], n, slots)
        self.lenses = align.lenses(self.farm)

    # ---- reading --------------------------------------------------------------------------------------------

    def _path(self, side: str) -> Path:
        return self.farm.root / "labels" / ("seeding.jsonl" if side == "S" else "growing.jsonl")

    def _lines(self, side: str) -> list[dict]:
        return self.farm.seeding_labels(True) if side == "S" else self.farm.growing_labels(True)

    def labelled(self) -> dict[str, int]:
        """Image -> rafts labelled on it, for every labelled image."""
        out = {lab["image"]: 1 for lab in self._lines("S")}
        out.update({lab["image"]: len(lab["rafts"]) for lab in self._lines("G")})
        return out

    def suggested(self) -> list[str]:
        """Images in the order worth labelling: taking turns over the robots (so a handful
        covers every camera), seeding and bench alternately, a bench's first capture first
        (the one adaptation reads)."""
        queues: dict[str, list[Image]] = {}
        for im in sorted(self.images.values(), key=lambda i: (i.capture, i.time)):
            queues.setdefault(im.robot, []).append(im)
        sides = {s: [r for r in sorted(queues) if self.images[queues[r][0].image].side == s] for s in "SG"}
        out: list[str] = []
        turn = 0
        while any(queues.values()):
            for s in ("S", "G") if turn % 2 == 0 else ("G", "S"):
                for robot in sides[s]:
                    if queues[robot]:
                        out.append(queues[robot].pop(0).image)
                        break
                sides[s] = sides[s][1:] + sides[s][:1]
            turn += 1
        return out

    def overview(self) -> dict:
        done = self.labelled()
        return {
            "farm": str(self.farm.root), "grid": {"rows": self.farm.rows, "cols": self.farm.cols},
            "border": self.border, "proposals": self.models is not None,
            "images": [{**vars(im), "labelled": done.get(im.image)} for im in self.images.values()],
            "suggested": self.suggested(),
        }  # fmt: skip

    def image(self, rel: str) -> Image:
        im = self.images.get(rel)
        if im is None:
            raise LabelError(f"{rel!r} is not an image of {self.farm.root / 'farm.json'}")
        return im

    def label(self, rel: str) -> dict:
        """An image's label as the page edits it: each raft's four outer grid corners."""
        im = self.image(rel)
        rows, cols = self.farm.rows, self.farm.cols
        for lab in self._lines(im.side):
            if lab["image"] == rel:
                rafts = [lab] if im.side == "S" else lab["rafts"]
                return {"image": rel, "rafts": [
                    {"slot": int(r.get("slot", 0)), "grid": outer_corners(r["vertices"], rows, cols).tolist()}
                    for r in rafts]}  # fmt: skip
        return {"image": rel, "rafts": None}

    def grid(self, rel: str, clicked) -> dict:
        im = self.image(rel)
        v, c = grid_from_corners(self.lenses[im.robot], np.asarray(clicked, np.float64), self.farm.rows,
                                 self.farm.cols, self.border)  # fmt: skip
        return {"vertices": v.tolist(), "corners": c.tolist()}

    def propose(self, rel: str) -> dict:
        """The rafts the model set finds in an image, as outer grid corners."""
        if self.models is None:
            raise LabelError("no model set given (nqr-train label --models DIR)")
        im = self.image(rel)
        side = im.side
        m = self.models
        rows, cols = self.farm.rows, self.farm.cols
        geo = align.CropGeometry(rows, cols, int(m.conf(f"vertex_{side}")["crop_ppc"]))
        fits = align.align_image(self.farm.image(rel), self.lenses[im.robot], m.keypoint("box"),
                                 m.keypoint(f"vertex_{side}"), geo, self.border,
                                 align.AlignConf(box_scale=int(m.conf("box")["box_scale"])), im.slots)  # fmt: skip
        ok = [f for f in fits if f.ok][: im.slots]
        return {"image": rel, "rafts": [{"slot": n, "grid": outer_corners(ok[i].vertices, rows, cols).tolist()}
                                        for n, i in enumerate(reading_order([f.corners for f in ok]))]}  # fmt: skip

    # ---- writing --------------------------------------------------------------------------------------------

    def save(self, rel: str, rafts) -> dict:
        """Write an image's label, replacing its earlier line. A bench image may hold no raft
        (an empty bench is a label too: nothing there to find)."""
        im = self.image(rel)
        if not isinstance(rafts, list):
            raise LabelError("'rafts' must be a list")
        if im.side == "S" and len(rafts) != 1:
            raise LabelError(f"a seeding image holds one raft, not {len(rafts)}")
        if len(rafts) > im.slots:
            raise LabelError(f"{im.robot}'s bench has {im.slots} slots, not {len(rafts)}")
        cut = []
        for n, r in enumerate(rafts):
            if not isinstance(r, dict) or "grid" not in r:
                raise LabelError(f"raft {n}: needs 'grid', four [x, y] corners")
            slot = r.get("slot", 0) if im.side == "G" else 0
            if not isinstance(slot, int) or isinstance(slot, bool) or not 0 <= slot < im.slots:
                raise LabelError(f"raft {n}: slot {slot!r} is not one of 0..{im.slots - 1}")
            try:
                v, c = grid_from_corners(self.lenses[im.robot], np.asarray(r["grid"], np.float64), self.farm.rows,
                                         self.farm.cols, self.border)  # fmt: skip
            except (TypeError, ValueError) as e:
                raise LabelError(f"raft {n}: {e}") from None
            w, h = self.lenses[im.robot].width, self.lenses[im.robot].height
            if not ((c[:, 0] >= -0.5) & (c[:, 0] <= w - 0.5) & (c[:, 1] >= -0.5) & (c[:, 1] <= h - 0.5)).all():
                raise LabelError(f"raft {n}: its outline leaves the {w} x {h} image")
            cut.append((slot, v, c))
        slots = [s for s, _, _ in cut]
        if len(set(slots)) != len(slots):
            raise LabelError(f"two rafts in one slot: {sorted(slots)}")
        rnd = lambda a: [[round(float(x), 2), round(float(y), 2)] for x, y in a]  # noqa: E731
        base = {"image": rel, "robot": im.robot, "time": im.time}
        if im.side == "S":
            _, v, c = cut[0]
            line = {**base, "raft": f"{im.robot}/{Path(rel).stem}", "corners": rnd(c), "vertices": rnd(v), "seeds": []}
        else:
            line = {**base, "capture": im.capture, "rafts": [
                {"slot": s, "rotated_180": False, "corners": rnd(c), "vertices": rnd(v)} for s, v, c in sorted(
                    cut, key=lambda x: x[0])]}  # fmt: skip
        with self._lock:
            self._write(im.side, rel, line)
        return {"image": rel, "rafts": len(cut)}

    def remove(self, rel: str) -> dict:
        im = self.image(rel)
        with self._lock:
            self._write(im.side, rel, None)
        return {"image": rel, "rafts": None}

    def _write(self, side: str, rel: str, line: dict | None) -> None:
        lines = self._lines(side)
        at = next((i for i, lab in enumerate(lines) if lab["image"] == rel), None)
        if at is None and line is not None:
            lines.append(line)
        elif at is not None and line is not None:
            lines[at] = line
        elif at is not None:
            del lines[at]
        path = self._path(side)
        path.parent.mkdir(exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("".join(json.dumps(x) + "\n" for x in lines))
        os.replace(tmp, path)


# ---- the web server ----------------------------------------------------------------------------------------


def handler(lab: Labeller):
    class Handler(BaseHTTPRequestHandler):
        server_version = "nqr-label"

        def log_message(self, fmt, *args):  # quiet: one line per save is enough
            pass

        def _send(self, status: int, body: bytes, ctype: str):
            self.send_response(status)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def _json(self, status: int, obj):
            self._send(status, json.dumps(obj).encode(), "application/json")

        def _error(self, status: int, msg: str):
            self._json(status, {"error": msg})

        def do_GET(self):
            url = urlparse(self.path)
            q = parse_qs(url.query)
            try:
                if url.path == "/":
                    return self._send(200, PAGE.read_bytes(), "text/html; charset=utf-8")
                if url.path == "/api/images":
                    return self._json(200, lab.overview())
                if url.path == "/api/label":
                    return self._json(200, lab.label(q.get("image", [""])[0]))
                if url.path.startswith("/image/"):
                    im = lab.image(unquote(url.path[len("/image/") :]))
                    body = (lab.farm.root / im.image).read_bytes()
                    ctype = "image/png" if im.image.lower().endswith(".png") else "image/jpeg"
                    return self._send(200, body, ctype)
                return self._error(404, f"no such page: {url.path}")
            except LabelError as e:
                return self._error(404, str(e))
            except (OSError, DatasetError) as e:
                return self._error(500, str(e))

        def do_POST(self):
            url = urlparse(self.path)
            try:
                n = int(self.headers.get("Content-Length", "0"))
            except ValueError:
                return self._error(400, "bad Content-Length")
            if not 0 <= n <= MAX_BODY:
                return self._error(413, f"a request of {n} bytes; at most {MAX_BODY}")
            try:
                req = json.loads(self.rfile.read(n) or b"{}")
                if not isinstance(req, dict) or not isinstance(req.get("image"), str):
                    raise LabelError("the request must be a JSON object naming an 'image'")
                if url.path == "/api/grid":
                    return self._json(200, lab.grid(req["image"], req.get("grid")))
                if url.path == "/api/save":
                    out = lab.save(req["image"], req.get("rafts"))
                    print(f"labelled {out['image']}: {out['rafts']} raft(s)", flush=True)
                    return self._json(200, out)
                if url.path == "/api/remove":
                    return self._json(200, lab.remove(req["image"]))
                if url.path == "/api/propose":
                    return self._json(200, lab.propose(req["image"]))
                return self._error(404, f"no such action: {url.path}")
            except json.JSONDecodeError as e:
                return self._error(400, f"not JSON: {e}")
            except (LabelError, TypeError) as e:
                return self._error(400, str(e))
            except (OSError, DatasetError) as e:
                return self._error(500, str(e))

    return Handler


def serve(lab: Labeller, host: str, port: int) -> ThreadingHTTPServer:
    """A server for `lab`, bound and not yet serving (port 0: any free port)."""
    return ThreadingHTTPServer((host, port), handler(lab))


def border_of(models, given: float | None) -> float:
    """The foam border in cells: given, else the model set's (what its box network was
    trained to find), else the simulator's 0.375."""
    if given is not None:
        b = given
    elif models is not None:
        b = float(models.conf("box")["border"])
    else:
        b = 0.375
    if not (math.isfinite(b) and 0 <= b < 5):
        raise DatasetError(f"border {b}: not a width in cells (0 to 5)")
    return b
