"""`nqr-train label`: four clicks a raft give the farm's own labels, over the page's HTTP API."""

import json
import os
import subprocess
import sys
import threading
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from nqr_train import align, label
from nqr_train import train_keypoints as tk
from nqr_train.dataset import Farm
from nqr_train.evaluate import Models

ROOT = Path(__file__).resolve().parents[2]


def _close(a, b) -> float:
    """Largest point error of two vertex lists, either reading of a raft (labels follow the
    raft, the tool reads it from the image)."""
    a, b = np.asarray(a), np.asarray(b)
    return min(np.abs(a - b).max(), np.abs(a[::-1] - b).max())


def _close_raft(mine: dict, theirs: dict) -> float:
    """Largest error over a raft's vertices and outline corners, in the reading that fits
    the vertices (an outline read from the far corner is rolled by two, not reversed)."""
    v, w = np.asarray(mine["vertices"]), np.asarray(theirs["vertices"])
    turned = np.abs(v[::-1] - w).max() < np.abs(v - w).max()
    c = np.roll(np.asarray(mine["corners"]), 2, axis=0) if turned else np.asarray(mine["corners"])
    return max(np.abs((v[::-1] if turned else v) - w).max(), np.abs(c - np.asarray(theirs["corners"])).max())


def _unlabelled_copy(farm: Path, to: Path) -> Path:
    to.mkdir()
    for name in ("farm.json", "cameras", "seeding", "growing"):
        os.symlink(farm / name, to / name)
    return to


@pytest.fixture(scope="module")
def fisheye_farm(tmp_path_factory) -> Path:
    from nqr_train.sim import config
    from nqr_train.sim import farm as sim

    out = tmp_path_factory.mktemp("fisheye")
    sim.generate(config.preset("paper", growers=3, seed=42, captures=1, grow_fisheye=1.0), out, workers=1,
                 progress=False)  # fmt: skip
    return out


@pytest.mark.parametrize("which", ["pinhole", "fisheye growers"])
def test_four_clicked_corners_give_every_vertex_and_the_outline_through_the_lens(which, request):
    farm = Farm.open(request.getfixturevalue("small_farm" if which == "pinhole" else "fisheye_farm"))
    lenses = align.lenses(farm)
    rows, cols = farm.rows, farm.cols
    rafts = [(lab["robot"], lab) for lab in farm.seeding_labels()]
    rafts += [(lab["robot"], r) for lab in farm.growing_labels() for r in lab["rafts"]]
    assert len(rafts) > 25
    rng = np.random.default_rng(0)
    worst = 0.0
    for robot, r in rafts:
        clicked = label.outer_corners(r["vertices"], rows, cols)[rng.permutation(4)]  # any order
        v, c = label.grid_from_corners(lenses[robot], clicked, rows, cols, 0.375)
        worst = max(worst, _close_raft({"vertices": v, "corners": c}, r))
    # The simulator's labels are the lens's own projections: a homography of the clicked
    # corners in the undistorted image, put back through the lens, is them.
    assert worst < 0.05, worst
    # A straight homography in the raw image is not: the lens bends the grid.
    r = rafts[0][1]
    H = align.fit_grid(np.array([[0, 0], [cols, 0], [cols, rows], [0, rows]], float),
                       label.outer_corners(r["vertices"], rows, cols))  # fmt: skip
    assert _close(align.apply_h(H, align.grid_points(rows, cols)), r["vertices"]) > 0.5


def test_bad_corners_are_refused_with_the_reason(small_farm):
    farm = Farm.open(small_farm)
    lens = align.lenses(farm)[farm.seeding_labels()[0]["robot"]]
    with pytest.raises(label.LabelError, match="four corners"):
        label.grid_from_corners(lens, np.zeros((3, 2)), 8, 12, 0.375)
    with pytest.raises(label.LabelError, match="convex"):
        label.grid_from_corners(lens, np.array([[100, 100], [200, 100], [150, 100.5], [100, 101]]), 8, 12, 0.375)
    with pytest.raises(label.LabelError, match="four corners"):
        label.grid_from_corners(lens, np.array([[np.nan, 1], [2, 1], [2, 2], [1, 2]]), 8, 12, 0.375)


@pytest.fixture()
def server(small_farm, tmp_path):
    farm = Farm.open(_unlabelled_copy(small_farm, tmp_path / "farm"))
    lab = label.Labeller(farm, 0.375, Models(ROOT / "models"))
    srv = label.serve(lab, "127.0.0.1", 0)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield lab, f"http://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()


def _call(url: str, body=None, raw: bytes | None = None):
    data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
    try:
        with urllib.request.urlopen(urllib.request.Request(url, data=data), timeout=30) as r:
            out = r.read()
            return r.status, (json.loads(out) if r.headers["Content-Type"] == "application/json" else out)
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def test_labels_saved_through_the_page_are_the_farm_s_own_and_train(small_farm, server):
    lab, url = server
    truth = Farm.open(small_farm)
    rows, cols = truth.rows, truth.cols
    status, page = _call(url + "/")
    assert status == 200 and b"<canvas" in page
    status, over = _call(url + "/api/images")
    assert status == 200 and over["grid"] == {"rows": rows, "cols": cols}
    assert all(im["labelled"] is None for im in over["images"])
    first = over["suggested"][:4]
    sides = [next(i["side"] for i in over["images"] if i["image"] == n) for n in first]
    assert sorted(sides) == ["G", "G", "S", "S"], (first, sides)  # a handful covers both sides
    growers = {i["robot"] for i in over["images"] if i["side"] == "G"}
    robot = {i["image"]: i["robot"] for i in over["images"]}
    assert {robot[n] for n in over["suggested"][: 2 * len(growers)]} >= growers  # and every camera

    seed = truth.seeding_labels()[0]
    clicked = label.outer_corners(seed["vertices"], rows, cols).tolist()
    status, out = _call(url + "/api/save", {"image": seed["image"], "rafts": [{"grid": clicked}]})
    assert status == 200 and out["rafts"] == 1, out
    bench = next(g for g in truth.growing_labels() if len(g["rafts"]) >= 3)
    rafts = [{"slot": r["slot"], "grid": label.outer_corners(r["vertices"], rows, cols).tolist()}
             for r in bench["rafts"]]  # fmt: skip
    status, out = _call(url + "/api/save", {"image": bench["image"], "rafts": rafts})
    assert status == 200 and out["rafts"] == len(rafts), out
    # Labelled again: the line is replaced, not added.
    status, _ = _call(url + "/api/save", {"image": seed["image"], "rafts": [{"grid": clicked[::-1]}]})
    assert status == 200

    farm = Farm.open(lab.farm.root)
    (s,) = farm.seeding_labels()
    assert (s["image"], s["robot"], s["time"], s["raft"]) == (seed["image"], seed["robot"], seed["time"], seed["raft"])
    assert _close_raft(s, seed) < 0.05
    assert s["seeds"] == []  # not labelled, as docs/dataset.md allows
    (g,) = farm.growing_labels()
    assert g["capture"] == bench["capture"] and [r["slot"] for r in g["rafts"]] == [r["slot"] for r in bench["rafts"]]
    for mine, theirs in zip(g["rafts"], bench["rafts"], strict=True):
        assert _close_raft(mine, theirs) < 0.05
    status, back = _call(url + f"/api/label?image={bench['image']}")
    assert status == 200 and len(back["rafts"]) == len(rafts)
    status, over = _call(url + "/api/images")
    done = {i["image"]: i["labelled"] for i in over["images"] if i["labelled"] is not None}
    assert done == {seed["image"]: 1, bench["image"]: len(rafts)}

    # What training reads of them: one box sample per image, one vertex crop per raft.
    boxes = tk.box_samples([lab.farm.root], 4, progress=False)
    assert (len(boxes["seeding"]), len(boxes["growing"])) == (1, 1)
    geo = align.CropGeometry(rows, cols, 12)
    assert len(tk.vertex_samples([lab.farm.root], "G", geo, 0.375, 0.0, 1, 0, progress=False)) == len(rafts)

    status, _ = _call(url + "/api/remove", {"image": seed["image"]})
    assert status == 200 and Farm.open(lab.farm.root).seeding_labels() == []


def test_the_page_refuses_what_is_not_a_label_and_serves_only_the_farm_s_images(small_farm, server):
    lab, url = server
    farm = Farm.open(small_farm)
    rows, cols = farm.rows, farm.cols
    seed = farm.seeding_labels()[0]
    bench = next(g for g in farm.growing_labels() if len(g["rafts"]) >= 2)
    grid = [label.outer_corners(r["vertices"], rows, cols).tolist() for r in bench["rafts"]]
    cases = [
        ({"image": seed["image"], "rafts": [{"grid": grid[0]}, {"grid": grid[1]}]}, "one raft"),
        ({"image": bench["image"], "rafts": [{"slot": 0, "grid": grid[0]}, {"slot": 0, "grid": grid[1]}]}, "slot"),
        ({"image": bench["image"], "rafts": [{"slot": 99, "grid": grid[0]}]}, "slot 99"),
        ({"image": bench["image"], "rafts": [{"slot": 0, "grid": [[1, 2]]}]}, "four corners"),
        ({"image": bench["image"], "rafts": [{"slot": 0, "grid": [[-900, -900], [5, -900], [5, 5], [-900, 5]]}]},
         "leaves"),
        ({"image": "farm.json", "rafts": []}, "not an image"),
        ({"image": bench["image"], "rafts": "all of them"}, "list"),
        ([1, 2], "JSON object"),
    ]  # fmt: skip
    for body, why in cases:
        status, out = _call(url + "/api/save", body)
        assert status == 400 and why in out["error"], (body, status, out)
    status, out = _call(url + "/api/save", raw=b"{not json")
    assert status == 400 and "not JSON" in out["error"]
    assert not (lab.farm.root / "labels" / "growing.jsonl").exists(), "nothing refused was written"
    for path in ("/image/../farm.json", "/image/farm.json", "/image/cameras/" + seed["robot"] + ".json",
                 "/image/%2e%2e/%2e%2e/etc/passwd", "/etc/passwd"):  # fmt: skip
        status, out = _call(url + path)
        assert status == 404 and "error" in out, (path, status)
    status, img = _call(url + "/image/" + seed["image"])
    assert status == 200 and img == (small_farm / seed["image"]).read_bytes()


def test_the_model_set_proposes_the_rafts_of_a_farm_it_fits(small_farm, server):
    """The committed models on a paper farm: every raft of a bench proposed, each within a
    pixel or two of its label, in the bench's slots."""
    lab, url = server
    farm = Farm.open(small_farm)
    rows, cols = farm.rows, farm.cols
    bench = max(farm.growing_labels(), key=lambda g: len(g["rafts"]))
    status, out = _call(url + "/api/propose", {"image": bench["image"]})
    assert status == 200, out
    assert len(out["rafts"]) == len(bench["rafts"]), out
    want = [label.outer_corners(r["vertices"], rows, cols) for r in bench["rafts"]]
    for p in out["rafts"]:
        err = min(_close(align.image_order(np.array(p["grid"])), align.image_order(w)) for w in want)
        assert err < 3.0, (p, err)
    assert sorted(p["slot"] for p in out["rafts"]) == list(range(len(bench["rafts"])))
    seed = farm.seeding_labels()[0]
    status, out = _call(url + "/api/propose", {"image": seed["image"]})
    assert status == 200 and len(out["rafts"]) == 1, out


def test_the_command_serves_the_page_on_the_port_it_names(small_farm, tmp_path):
    farm = _unlabelled_copy(small_farm, tmp_path / "farm")
    env = {**os.environ, "PYTHONPATH": str(ROOT / "python-train")}
    proc = subprocess.Popen([sys.executable, "-m", "nqr_train", "label", "--data", str(farm), "--port", "0"],
                            stdout=subprocess.PIPE, text=True, env=env)  # fmt: skip
    try:
        line = proc.stdout.readline()
        assert "0 labelled" in line and "http://127.0.0.1:" in line, line
        url = line.split("open ")[1].split()[0].rstrip("/")
        status, over = _call(url + "/api/images")
        assert status == 200 and over["proposals"] is False and len(over["images"]) > 20
        status, out = _call(url + "/api/propose", {"image": over["suggested"][0]})
        assert status == 400 and "--models" in out["error"]
    finally:
        proc.terminate()
        proc.wait(10)
    bad = subprocess.run([sys.executable, "-m", "nqr_train", "label", "--data", str(tmp_path / "nowhere")],
                         capture_output=True, text=True, env=env)  # fmt: skip
    assert bad.returncode == 1 and "farm.json: file not found" in bad.stderr, bad.stderr
