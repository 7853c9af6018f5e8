"""The outside renderer: a farm in the dataset format that both readers take, labels that
sit where the image shows the raft, and no drawing code shared with the simulator."""

import ast
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from nqr_train import outside
from nqr_train.dataset import Farm


@pytest.fixture(scope="module")
def outside_farm(tmp_path_factory):
    d = tmp_path_factory.mktemp("outside") / "farm"
    outside.generate(d, seed=7, growers=2, workers=1)
    return d


def test_it_imports_nothing_of_the_simulator():
    # The point of a second renderer: a look the simulator cannot draw, from code it
    # does not share.
    tree = ast.parse(Path(outside.__file__).read_text())
    names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    for n in ast.walk(tree):
        if isinstance(n, ast.ImportFrom):
            names += [f"{'.' * n.level}{n.module or ''}.{a.name}" for a in n.names]
    assert not [n for n in names if "sim" in n.split(".")], names


def test_the_farm_is_full_benches_with_an_open_set(outside_farm):
    f = Farm.open(outside_farm)
    grows = f.growing_labels()
    assert len(grows) == 2 and all(len(lab["rafts"]) == 10 for lab in grows)
    corr = f.correspondence()
    seeding = {lab["raft"] for lab in f.seeding_labels()}
    grow_ids = {f"{lab['robot']}/{r['slot']}" for lab in grows for r in lab["rafts"]}
    pairs = corr["pairs"]
    assert len({p["seeding"] for p in pairs}) == len(pairs) == len({(p["grower"], p["slot"]) for p in pairs})
    assert {f"{p['grower']}/{p['slot']}" for p in pairs} | set(corr["grow_rafts_without_seeding_image"]) == grow_ids
    assert {p["seeding"] for p in pairs} | set(corr["seeding_rafts_never_placed"]) == seeding
    assert not {p["seeding"] for p in pairs} & set(corr["seeding_rafts_never_placed"])
    assert not {f"{p['grower']}/{p['slot']}" for p in pairs} & set(corr["grow_rafts_without_seeding_image"])
    # A pair's turn is the bench label's, and the labels follow the raft: vertex 0 (the raft
    # frame's origin) is top right of the raft's centre as the bench holds it, bottom left
    # when it was put down turned.
    turned = {(lab["robot"], r["slot"]): r["rotated_180"] for lab in grows for r in lab["rafts"]}
    assert all(turned[(p["grower"], p["slot"])] == p["rotated_180"] for p in pairs)
    assert len(set(turned.values())) == 2
    for lab in grows:
        for r in lab["rafts"]:
            v = np.array(r["vertices"])
            dx, dy = v[0] - v.mean(0)
            assert (dx > 0 > dy) if not r["rotated_180"] else (dx < 0 < dy), (lab["image"], r["slot"])
    # Every grow raft was photographed 7-14 days after seeding, the seeder's window.
    seeded = {lab["raft"]: lab["time"] for lab in f.seeding_labels()}
    grown = {lab["robot"]: lab["time"] for lab in grows}
    for p in pairs:
        gap = np.datetime64(grown[p["grower"]][:-1]) - np.datetime64(seeded[p["seeding"]][:-1])
        days = gap / np.timedelta64(1, "D")
        assert 7 <= days <= 14, (p, days)


def test_seeding_numbers_follow_each_seeder_s_clock(outside_farm):
    f = Farm.open(outside_farm)
    for s in ("S00", "S01"):
        labs = sorted((lab for lab in f.seeding_labels() if lab["robot"] == s), key=lambda lab: lab["raft"])
        assert labs, s
        assert [lab["time"] for lab in labs] == sorted(lab["time"] for lab in labs)
        assert [lab["raft"] for lab in labs] == [f"{s}/{n:06d}" for n in range(len(labs))]


def _undistorted(f: Farm, robot: str, pts) -> np.ndarray:
    cam = f.camera(robot)
    K, dist = np.array(cam["K"]), np.array(cam["dist"])
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    src = np.array(pts, np.float64).reshape(-1, 1, 2)
    return cv2.undistortPoints(src, K, dist, None, K, None, crit).reshape(-1, 2)


def test_labelled_grids_are_flat_squares_through_the_published_lens(outside_farm):
    # The wall tops are a plane: with the calibration the farm publishes undone, one
    # homography carries the grid (u, v) onto every labelled vertex. Labels projected
    # through another lens than the published one are not.
    f = Farm.open(outside_farm)
    grid = np.array([[c, r] for r in range(f.rows + 1) for c in range(f.cols + 1)], np.float64)
    rafts = [(lab["robot"], lab["vertices"]) for lab in f.seeding_labels()[:5]]
    rafts += [(lab["robot"], r["vertices"]) for lab in f.growing_labels() for r in lab["rafts"]]
    for robot, vertices in rafts:
        pts = _undistorted(f, robot, vertices)
        H, _ = cv2.findHomography(grid, pts)
        fit = cv2.perspectiveTransform(grid.reshape(-1, 1, 2), H).reshape(-1, 2)
        assert np.abs(fit - pts).max() < 0.05, robot


def test_the_labels_sit_on_the_walls_the_image_shows(outside_farm):
    # Grid vertices are wall crossings, tray-coloured; cell centres are soil or leaves. On
    # the seeding images and on every raft of the tilted grower cameras.
    f = Farm.open(outside_farm)
    tray = outside.make_tray(7, f.rows, f.cols)
    rafts = [(lab["image"], lab["vertices"]) for lab in f.seeding_labels()[:3]]
    rafts += [(lab["image"], r["vertices"]) for lab in f.growing_labels() for r in lab["rafts"]]
    t = tray.colour / np.linalg.norm(tray.colour)
    for image, vertices in rafts:
        img = f.image(image).astype(np.float64) / 255
        v = np.array(vertices).reshape(f.rows + 1, f.cols + 1, 2)
        inner = v[1:-1, 1:-1].reshape(-1, 2)
        centres = ((v[:-1, :-1] + v[1:, 1:]) / 2).reshape(-1, 2)

        def hue_distance(pts, img=img):
            px = img[np.round(pts[:, 1]).astype(int), np.round(pts[:, 0]).astype(int)]
            px = px / np.linalg.norm(px, axis=1, keepdims=True)
            return np.median(np.linalg.norm(px - t, axis=1))

        assert hue_distance(inner) < 0.5 * hue_distance(centres), image


def test_the_same_seed_draws_the_same_farm_whatever_the_workers(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for d, workers in ((a, 1), (b, 2)):
        outside.generate(d, seed=11, growers=1, workers=workers)
    for rel in ("farm.json", "labels/seeding.jsonl", "labels/growing.jsonl", "truth/correspondence.json"):
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    for rel in ("growing/G000/0000.jpg", "seeding/S00/000003.jpg", "seeding/S01/000000.jpg"):
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    with pytest.raises(FileExistsError, match="not empty"):
        outside.generate(a, seed=11, growers=1, workers=1)
    assert json.loads((a / "summary.json").read_text())["renderer"] == "outside"


def test_which_side_fails_reads_the_labelled_seeds_where_there_is_no_truth_file(outside_farm):
    # No truth/seeds.npz or growth.npz here: the labelled seeds stand in for true seeds,
    # and the rows that would need true plant cover say they have nothing to score.
    from nqr_train import seedplant

    models = Path(__file__).resolve().parents[2] / "models-wild"
    res = seedplant.measure(outside_farm, models, progress=False)
    assert res["queries"] > 10
    assert res["true seeds, soil-contrast plants"]["top1"] >= 30.0, res  # chance: 1 in 20
    assert res["detected seeds, true plants"] is None and res["true seeds, true plants"] is None
    assert res["seeds_per_raft"]["true"] > 50
