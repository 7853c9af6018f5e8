"""End to end: real daemons (a Zenoh router, growers, a seeder) on loopback match a small
simulated farm; a restarted seeder loses no decision; a restarted grower and a restarted
router are caught up; malformed and foreign payloads are dropped and counted; the Python
Zenoh client decodes what the daemons publish from docs/protocol.md alone."""

import json
import os
import re
import shutil
import socket
import sqlite3
import subprocess
import time
from datetime import datetime, timedelta
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
import zenoh
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import maximum_bipartite_matching

from nqr_train import protocol
from nqr_train.dataset import Farm
from nqr_train.farmrun import PROFILE, FarmRun, binary
from nqr_train.sim import config, farm


def _free_port() -> int:
    # Two consecutive free ports: the router's and the relay's.
    for _ in range(50):
        with socket.socket() as a, socket.socket() as b:
            a.bind(("127.0.0.1", 0))
            port = a.getsockname()[1]
            try:
                b.bind(("127.0.0.1", port + 1))
                return port
            except OSError:
                continue
    raise RuntimeError("no free port pair")


@pytest.fixture(scope="module")
def small_farm(tmp_path_factory):
    for name in ("nqr-seeder", "nqr-grower"):
        binary(name, PROFILE)  # built by scripts/test
    d = tmp_path_factory.mktemp("farm") / "paper-g4"
    farm.generate(config.preset("paper", growers=4, seed=77, captures=1), d, workers=1, progress=False)
    return Farm.open(d)


def _max_matching(rows: list[list]) -> int:
    """Size of a maximum matching of rows to the columns each lists."""
    cols = sorted({c for r in rows for c in r})
    m = np.zeros((len(rows), max(len(cols), 1)), dtype=np.int8)
    for i, r in enumerate(rows):
        m[i, [cols.index(c) for c in r]] = 1
    return int((maximum_bipartite_matching(csr_matrix(m), perm_type="column") >= 0).sum())


def _guess_cells(page: str) -> list[tuple[str, str]]:
    """(grower, text) of every bench cell of the seeder's page that holds a best guess."""

    class Cells(HTMLParser):
        def __init__(self):
            super().__init__()
            self.grower, self.cell, self.out = None, None, []

        def handle_starttag(self, tag, attrs):
            a = dict(attrs)
            if tag == "th":
                self.grower = ""
            if tag == "td" and a.get("class") == "guess" and a.get("title") is not None:
                self.cell = ""

        def handle_data(self, data):
            if self.cell is not None:
                self.cell += data
            elif self.grower == "":
                self.grower = data

        def handle_endtag(self, tag):
            if tag == "td" and self.cell is not None:
                self.out.append((self.grower, self.cell))
                self.cell = None

    p = Cells()
    p.feed(page)
    return p.out


def _wait(cond, timeout: float, what: str):
    t0 = time.time()
    while time.time() - t0 < timeout:
        v = cond()
        if v:
            return v
        time.sleep(0.5)
    raise AssertionError(f"timed out waiting for {what}")


def _listener(port: int, seen: list):
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    c.insert_json5("scouting/multicast/enabled", "false")
    s = zenoh.open(c)
    s.declare_subscriber("nqr/v1/**", lambda sample: seen.append(bytes(sample.payload.to_bytes())))
    return s


def _publish(port: int, key: str, payload: bytes, query: bool = False) -> int:
    """Put (or query with) a payload; how many replies came back."""
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    c.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(c) as s:
        time.sleep(0.5)
        if query:
            return sum(1 for r in s.get(key, payload=payload, timeout=3.0) if r.ok is not None)
        s.put(key, payload)
        time.sleep(0.5)
        return 0


def test_daemons_match_the_farm_and_survive_restarts(small_farm, tmp_path):
    port = _free_port()
    run = FarmRun(small_farm, tmp_path / "robots", port, profile=PROFILE, settle_s=2.0)
    run.layout()
    expected = run.expected_queries()
    assert expected >= 8
    seen: list[bytes] = []
    run.start()
    listener = None
    try:
        listener = _listener(port, seen)
        # The seeder writes its status once it has subscribed; a put before that is lost.
        _wait(lambda: run.status(), 60, "the seeder to start")
        run.feed_seeding()
        # Hostile input first: garbage, a wrong model version, a request for another grower.
        _publish(port, "nqr/v1/announce/G999", b"\x00garbage")
        _publish(port, "nqr/v1/announce/G998", b"NQR\x01\x01\x00\x00\x00\x07nqr-9.9\x04G998\x00\x00\x00\x00" + bytes(9))
        # A well-formed announcement naming G998, put under G997's key: someone pretending.
        model = protocol.model_id(json.loads((Path(run.models) / "manifest.json").read_text()))
        _publish(
            port,
            "nqr/v1/announce/G997",
            protocol.encode_announce(model, "G998", 0, 1_765_000_000_000, [(0, 0.9, 1, 2)]),
        )
        # Counted between seeding rafts, while the seeder works through them.
        _wait(lambda: run.status().get("bad_messages", 0) >= 3, 30, "the seeder to drop three bad messages")
        assert run.status()["dropped"].get("key") == 1, run.status()["dropped"]
        assert _publish(port, f"nqr/v1/request/{run.growers[1]}", b"NQR\x01\x03junk", query=True) == 0

        # The seeding rafts are in; kill the seeder (no clean shutdown) and bring it back.
        _wait(lambda: run.status().get("queries", 0) >= expected, 120, "seeding rafts encoded")
        run.stop(run.seeder, sig=9)
        run.start_seeder()
        _wait(lambda: run.status(), 60, "the seeder to restart")
        # A corrupt capture first: the grower logs it, counts it and goes on.
        (run.robot_dir(run.growers[2]) / "camera" / "9999.jpg").write_bytes(b"\xff\xd8 not a picture")
        run.feed_growing(0)
        # Once (nearly) every grow raft is announced, restart one grower and the router;
        # both must be caught up. Not earlier: growth goes out with the announcement, and
        # growth put while the router is down is lost (docs/protocol.md).
        _wait(lambda: run.status().get("candidates", 0) >= expected - 2, 180, "grow rafts announced")
        time.sleep(2.0)
        run.stop(run.growers[0])
        run.start_grower(run.growers[0])
        run.stop("router")
        time.sleep(1.0)
        run.start_router()
        _wait(lambda: run.status().get("decisions", 0) >= expected, 180, f"{expected} decisions")
        before = {d["raft"]: d for d in run.decisions()}
        # A decision survives a restart and is not made again.
        run.stop(run.seeder)
        run.start_seeder()
        _wait(lambda: run.status().get("queries", 0) >= expected, 60, "the seeder to reload")
        after = {d["raft"]: d for d in run.decisions()}
        assert before == after
        # The same raft photographed again after the restart: its grow raft already has
        # its origin, so no second seeding raft is matched to it.
        first = next(d for d in after.values() if d["matched"])
        shot = next(c for c in small_farm.meta["captures"] if c["image"].endswith(first["raft"].split("/")[1] + ".jpg"))
        again = run.robot_dir(run.seeder) / "camera" / "again.jpg"
        shutil.copyfile(small_farm.root / shot["image"], again.with_suffix(".part"))
        t = datetime.fromisoformat(shot["time"].replace("Z", "+00:00")).timestamp()
        os.utime(again.with_suffix(".part"), (t, t))
        os.replace(again.with_suffix(".part"), again)
        _wait(lambda: run.status().get("queries", 0) >= expected + 1, 60, "the raft seen again encoded")
        time.sleep(15)  # settle, rounds and requests: time enough for a second match
        matched = [(d["grower"], d["slot"]) for d in run.decisions() if d["matched"]]
        assert len(matched) == len(set(matched)), matched
        # Decisions stay queryable on Zenoh.
        c = zenoh.Config()
        c.insert_json5("mode", '"client"')
        c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        c.insert_json5("scouting/multicast/enabled", "false")
        with zenoh.open(c) as s:
            time.sleep(0.5)
            replies = [r.ok for r in s.get(f"nqr/v1/decision/{run.seeder}/**", timeout=5.0) if r.ok is not None]
        queried = {protocol.decode(bytes(r.payload.to_bytes()))["raft"] for r in replies}
        assert queried == set(after), (len(queried), len(after))
        res = run.score()
        assert res["decisions"] == expected and res["top1"] >= 80, res
        db = sqlite3.connect(run.robot_dir(run.seeder) / "seeder.sqlite")
        assert db.execute("SELECT COUNT(*) FROM growth").fetchone()[0] >= 4  # growth series reach the database
        # Guesses only for rafts without a match, one grow raft each, none matched (decisions read first:
        # the seeder rewrites its guesses after each decision); and as many as the rankings allow: at
        # least a maximum matching of the stored rankings (the 5 nearest each; the seeder's own lists
        # are longer) over the grow rafts left. On this farm every grow raft is usually taken, so that
        # bound is 0; test_a_seeder_that_decides_nothing_guesses_every_raft makes it bite.
        decided = run.decisions()
        guesses = db.execute("SELECT raft, grower, slot FROM guesses").fetchall()
        taken = {(d["grower"], d["slot"]) for d in decided if d["matched"]}
        announced = set(db.execute("SELECT grower, slot FROM candidates").fetchall())
        assert {g[0] for g in guesses} <= {d["raft"] for d in decided if not d["matched"]}, guesses
        assert len({(g[1], g[2]) for g in guesses}) == len(guesses) and not {(g[1], g[2]) for g in guesses} & taken
        open_ranked = [[(g, s) for g, s, _ in d["ranking"] if (g, s) not in taken and (g, s) in announced]
                       for d in decided if not d["matched"]]  # fmt: skip
        assert len(guesses) >= _max_matching(open_ranked), (guesses, open_ranked)
        _wait(lambda: run.status().get("guesses") == len(guesses), 10, f"status to count {len(guesses)} guesses")
        db.close()
    finally:
        if listener is not None:
            listener.close()
        codes = run.stop_all()
    # The seed-growth report from the seeder's own database and decisions.
    out = tmp_path / "growth"
    subprocess.run(
        [binary("nqr-seeder", PROFILE), "growth", "--seeder-config", run.robot_dir(run.seeder) / "seeder.toml",
         "--out", out], check=True, capture_output=True,
    )  # fmt: skip
    g = json.loads((out / "growth.json").read_text())
    assert g["links"] == "seeder decisions" and g["decisions_used"] >= expected // 2 and g["estimate"]["seeds"] > 100, g
    logs = "\n".join(p.read_text(errors="replace") for p in (tmp_path / "robots" / "logs").glob("*.log"))
    assert "panicked" not in logs
    assert "dropped a request" in (tmp_path / "robots" / "logs" / f"{run.growers[1]}.log").read_text()
    corrupt = (tmp_path / "robots" / "logs" / f"{run.growers[2]}.log").read_text()
    assert "skipped capture" in corrupt and "9999.jpg" in corrupt
    assert all(c == 0 for c in codes.values()), codes  # SIGTERM: clean stops

    # What the Python client heard decodes per docs/protocol.md.
    model = protocol.model_id(json.loads((Path(run.models) / "manifest.json").read_text()))
    kinds = {}
    for b in seen:
        try:
            m = protocol.decode(b)
        except protocol.WireError:
            continue  # the garbage sent above
        # Not the foreign-model or pretending announcements sent above; a decision that matched.
        if m["model"] == model and m.get("match", True) is not None and m.get("grower", run.growers[0]) in run.growers:
            kinds.setdefault(m["kind"], m)
    assert {"announce", "codes", "decision", "growth"} <= set(kinds), set(kinds)
    g = kinds["growth"]
    assert len(g["shares"]) == small_farm.rows * small_farm.cols * 25 and all(0 <= x <= 1 for x in g["shares"])
    a = kinds["announce"]
    assert a["grower"] in run.growers and a["rafts"] and 0 < a["rafts"][0]["score"] <= 1
    c = kinds["codes"]["codes"][0]
    assert c["pass"] == 0 and c["floats"] == 16 and abs(sum(x * x for x in c["code"]) - 1) < 0.05
    d = kinds["decision"]
    assert d["raft"].startswith("S00/") and d["match"]["passes"] >= 1


def test_a_seeder_that_decides_nothing_guesses_every_raft(small_farm, tmp_path):
    """A seeder whose max_distance no grow raft meets says "no match" for every seeding raft,
    and guesses for each it still keeps, over Zenoh's codes: one grow raft each, at least as
    many as a maximum matching of its stored rankings allows, and mostly the right one."""
    run = FarmRun(small_farm, tmp_path / "robots", _free_port(), profile=PROFILE, settle_s=2.0, growth=False,
                  max_distance=0.01)  # fmt: skip
    run.layout()
    truth = {p["seeding"]: (p["grower"], int(p["slot"])) for p in small_farm.correspondence()["pairs"]}
    # Retention (60 days back from the newest seeding image) forgets "no match" rafts
    # seeded earlier: they keep their decision and get no guess.
    seeded = {f"{c['robot']}/{Path(c['image']).stem}": datetime.fromisoformat(c["time"].replace("Z", "+00:00"))
              for c in small_farm.meta["captures"] if c["robot"] in run.seeders}  # fmt: skip
    kept = {r for r, t in seeded.items() if max(seeded.values()) - t <= timedelta(days=60)}
    assert 8 <= len(kept & set(truth)) < len(seeded), (len(kept), len(seeded))
    run.start()
    try:
        _wait(lambda: run.status(), 60, "the seeder to start")
        run.feed_seeding()
        run.feed_growing(0)
        _wait(lambda: len([d for d in run.decisions() if d["raft"] in truth]) >= run.expected_queries(), 180,
              "every raft tried")  # fmt: skip
        time.sleep(3.0)  # settle: the last rankings in, guesses made again
        forgotten = len(seeded) - len(kept)
        _wait(lambda: run.status()["forgotten_seeding_rafts"] == forgotten, 10, f"{forgotten} rafts forgotten")
        decided = run.decisions()
        assert decided and not any(d["matched"] for d in decided), [d for d in decided if d["matched"]]
        db = sqlite3.connect(run.robot_dir(run.seeder) / "seeder.sqlite")
        guesses = db.execute("SELECT raft, grower, slot FROM guesses").fetchall()
        announced = set(db.execute("SELECT grower, slot FROM candidates").fetchall())
        db.close()
        assert {g[0] for g in guesses} <= kept, guesses
        assert len({g[0] for g in guesses}) == len(guesses) and len({(g[1], g[2]) for g in guesses}) == len(guesses)
        rankings = [[(g, s) for g, s, _ in d["ranking"] if (g, s) in announced] for d in decided if d["raft"] in kept]
        bound = _max_matching(rankings)
        assert bound >= len(kept) // 2 and len(guesses) >= bound, (len(guesses), bound, len(kept))
        right = sum(1 for r, g, s in guesses if truth.get(r) == (g, s))
        assert right >= 0.8 * len(kept & set(truth)), (right, len(kept & set(truth)), guesses)
        _wait(lambda: run.status().get("guesses") == len(guesses), 10, f"status to count {len(guesses)} guesses")
        # The operator's view, read beside the running daemon, says the same.
        view = json.loads(subprocess.run(
            [binary("nqr-seeder", PROFILE), "rafts", "--config", run.robot_dir(run.seeder) / "seeder.toml", "--json"],
            check=True, capture_output=True, text=True).stdout)  # fmt: skip
        c = view["counts"]
        assert (c["matched"], c["guess"], c["no_match"]) == (0, len(guesses), len(decided) - len(guesses)), c
        assert {r["raft"]: (r["grower"], r["slot"]) for r in view["rafts"] if r["state"] == "guess"} == {
            g[0]: (g[1], g[2]) for g in guesses
        }
        assert not [p for p in view["problems"] if "status.json" in p], view["problems"]
        # The web page says the same: one amber cell per guess, on its grower's row.
        page_file = run.robot_dir(run.seeder) / "page.html"
        subprocess.run([binary("nqr-seeder", PROFILE), "rafts", "--config", run.robot_dir(run.seeder) / "seeder.toml",
                        "--html", page_file], check=True, capture_output=True)  # fmt: skip
        cells = _guess_cells(page_file.read_text())
        assert sorted(cells) == sorted((g[1], f"{g[0]}?") for g in guesses), (cells, guesses)
        assert (run.robot_dir(run.seeder) / "seeder.html").exists(), "the daemon writes its page_file too"
    finally:
        codes = run.stop_all()
    assert all(c == 0 for c in codes.values()), codes


def test_a_grower_of_another_model_set_is_refused_and_said(small_farm, tmp_path):
    """A grower left on another model set (the wild set, beside a seeder on models/): its
    messages are dropped and counted, none of its rafts joins the seeder's, and the
    operator's view says why."""
    run = FarmRun(small_farm, tmp_path / "robots", _free_port(), profile=PROFILE, settle_s=2.0, growth=False)
    run.layout()
    g = run.growers[0]
    toml = run.robot_dir(g) / "grower.toml"
    wild = Path(run.models).parent / "models-wild"
    toml.write_text(toml.read_text().replace(f'models = "{run.models}"', f'models = "{wild}"'))
    run.start()
    try:
        _wait(lambda: run.status(), 60, "the seeder to start")
        run.feed_growing(0)
        _wait(lambda: run.status().get("dropped", {}).get("model_version", 0) >= 1, 90, "the wild grower's drops")
        db = sqlite3.connect(run.robot_dir(run.seeder) / "seeder.sqlite")
        heard = {r[0] for r in db.execute("SELECT grower FROM candidates").fetchall()}
        db.close()
        assert g not in heard and heard, heard  # the other growers, on models/, are heard
        view = json.loads(subprocess.run(
            [binary("nqr-seeder", PROFILE), "rafts", "--config", run.robot_dir(run.seeder) / "seeder.toml", "--json"],
            check=True, capture_output=True, text=True).stdout)  # fmt: skip
        assert any("model_version" in p for p in view["problems"]), view["problems"]
        # A grower's own view: healthy while it runs, a problem (exit 1 with --check) once stopped.
        other = run.robot_dir(run.growers[1]) / "grower.toml"
        health = [binary("nqr-grower", PROFILE), "status", "--config", other, "--check"]
        _wait(lambda: subprocess.run(health, capture_output=True).returncode == 0, 30, "a healthy grower")
    finally:
        codes = run.stop_all()
    assert all(c == 0 for c in codes.values()), codes
    assert "model version" in (tmp_path / "robots" / "logs" / f"{run.seeder}.log").read_text()
    gone = subprocess.run(health, capture_output=True, text=True)
    assert gone.returncode == 1 and "not running" in gone.stdout, gone


def test_two_seeders_match_their_own_rafts_against_the_same_growers(tmp_path):
    d = tmp_path / "farm"
    farm.generate(config.preset("paper", growers=3, seeders=2, seed=78, captures=1), d, workers=1, progress=False)
    f = Farm.open(d)
    port = _free_port()
    # Authenticated robots behind an access-controlled router: each may say only its own.
    run = FarmRun(f, tmp_path / "robots", port, profile=PROFILE, settle_s=2.0, growth=False, secure=True)
    run.layout()
    assert run.seeders == ["S00", "S01"]
    expected = run.expected_queries()
    run.start()
    try:
        time.sleep(2.0)
        run.feed_seeding()
        run.feed_growing(0)
        # Seeding rafts with a grow raft on these benches; a raft seeded after every
        # capture has no candidate in its germination window and rightly stays open.
        _wait(lambda: run.score()["decisions"] >= expected, 180, "both seeders to decide")
        for s in run.seeders:
            mine = run.decisions(s)
            assert mine and all(x["raft"].startswith(f"{s}/") for x in mine), s
        res = run.score()
        assert res["decisions"] == expected and res["top1"] >= 80, res
    finally:
        codes = run.stop_all()
    assert all(c == 0 for c in codes.values()), codes


def _run_lens(tmp_path: Path, fisheye: float) -> dict:
    d = tmp_path / f"farm-{fisheye}"
    cfg = config.preset("paper", growers=3, seed=79, captures=1, grow_fisheye=fisheye)
    farm.generate(cfg, d, workers=1, progress=False)
    f = Farm.open(d)
    models = {f.camera(g)["model"] for g in ("G000", "G001", "G002")}
    assert models == {"opencv-fisheye" if fisheye else "opencv-pinhole"}, models
    run = FarmRun(f, tmp_path / f"robots-{fisheye}", _free_port(), profile=PROFILE, settle_s=2.0, growth=False)
    run.layout()
    expected = run.expected_queries()
    run.start()
    try:
        time.sleep(2.0)
        run.feed_seeding()
        run.feed_growing(0)
        _wait(lambda: run.score()["decisions"] >= expected, 180, "the seeder to decide")
        res = run.score()
    finally:
        codes = run.stop_all()
    assert all(c == 0 for c in codes.values()), codes
    assert res["decisions"] == expected, res
    return res


def test_growers_with_fisheye_cameras_match_as_their_pinhole_twins(tmp_path):
    # The same farm, its growers' cameras pinhole or fisheye: the daemons read the
    # fisheye calibrations, and the rafts and slots they decide are right as often
    # (within one raft of 14; this farm's two hard rafts are hard through either lens).
    pinhole, fisheye = _run_lens(tmp_path, 0.0), _run_lens(tmp_path, 1.0)
    assert fisheye["top1"] >= pinhole["top1"] - 7.2 and fisheye["top1"] >= 70, (pinhole, fisheye)


def test_growth_put_while_the_seeder_is_away_is_caught_up(tmp_path):
    """Growers capture while no seeder listens; a seeder that starts later asks each grower
    for the growth of the captures it announces and gets every message."""
    d = tmp_path / "farm"
    farm.generate(config.preset("easy", growers=2, captures=2, seed=11), d, workers=1, progress=False)
    run = FarmRun(Farm.open(d), tmp_path / "robots", _free_port(), profile=PROFILE, settle_s=2.0, secure=True)
    run.layout()
    run.start_router()
    time.sleep(0.5)
    for g in run.growers:
        run.start_grower(g)
    try:
        _wait(lambda: all(run.status(g) for g in run.growers), 60, "the growers to start")
        run.feed_growing(0)
        run.feed_growing(1)
        _wait(lambda: all(run.status(g).get("captures", 0) >= 2 for g in run.growers), 120, "both captures encoded")
        made = sum(run.status(g)["growth_published"] for g in run.growers)
        assert made >= 4, [run.status(g) for g in run.growers]
        run.start_seeder()  # it subscribes only now: every growth put so far went unheard

        def stored():
            db = sqlite3.connect(run.robot_dir(run.seeder) / "seeder.sqlite")
            try:
                return db.execute("SELECT COUNT(*) FROM growth").fetchone()[0] >= made
            except sqlite3.OperationalError:  # not created yet
                return False
            finally:
                db.close()

        _wait(stored, 90, f"{made} growth messages caught up")
        # They came because it asked (the status is rewritten every second).
        _wait(lambda: run.status().get("growth_asked", 0) >= 1, 10, "the seeder's asks in its status")
    finally:
        codes = run.stop_all()
    assert all(c == 0 for c in codes.values()), codes


def test_a_router_outage_while_growers_capture_loses_nothing(tmp_path):
    """The router stops for 60 s while every grower captures; once it is back, each
    seeding raft is decided exactly once and every growth message reaches the seeder."""
    d = tmp_path / "farm"
    farm.generate(config.preset("paper", growers=3, seed=91, captures=2), d, workers=1, progress=False)
    run = FarmRun(Farm.open(d), tmp_path / "robots", _free_port(), profile=PROFILE, settle_s=2.0)
    run.layout()
    expected = run.expected_queries()
    assert expected >= 4
    run.start()
    try:
        _wait(lambda: run.status(), 60, "the seeder to start")
        run.feed_seeding()
        _wait(lambda: run.status().get("queries", 0) >= expected, 120, "seeding rafts encoded")
        run.stop("router")
        for c in range(2):
            run.feed_growing(c)
        _wait(lambda: all(run.status(g).get("captures", 0) >= 2 for g in run.growers), 120, "captures encoded")
        made = sum(run.status(g)["growth_published"] for g in run.growers)
        time.sleep(max(0.0, 60 - 5))  # the rest of the minute without a router
        run.start_router()
        _wait(lambda: run.status().get("decisions", 0) >= expected, 240, f"{expected} decisions")

        def growth_rows():
            db = sqlite3.connect(run.robot_dir(run.seeder) / "seeder.sqlite")
            try:
                return db.execute("SELECT COUNT(*) FROM growth").fetchone()[0]
            finally:
                db.close()

        _wait(lambda: growth_rows() >= made, 120, f"{made} growth messages")
        matched = [(x["grower"], x["slot"]) for x in run.decisions() if x["matched"]]
        assert len(matched) == len(set(matched)), matched
        # Nothing lost: every seeding raft with a grow raft on these benches is decided
        # (how well is the other tests' business: 11 queries make a coarse top-1).
        assert run.score()["decisions"] == expected, run.score()
    finally:
        codes = run.stop_all()
    assert all(c in (0, None) for c in codes.values()), codes
    # Each match was made once: one "decided" line per seeding raft in the seeder's log.
    log = (tmp_path / "robots" / "logs" / f"{run.seeder}.log").read_text()
    decided = re.findall(r"decided: seeding raft (\S+) is", log)
    assert len(decided) >= expected and len(decided) == len(set(decided)), decided


def test_a_seeder_killed_between_storing_and_publishing_publishes_the_decision_once(tmp_path):
    d = tmp_path / "farm"
    farm.generate(config.preset("easy", growers=1, captures=1, seed=21), d, workers=1, progress=False)
    run = FarmRun(Farm.open(d), tmp_path / "robots", _free_port(), profile=PROFILE)
    run.layout()
    heard: list[dict] = []
    run.start_router()
    time.sleep(0.5)
    listener = _listener(run.port, [])
    listener.declare_subscriber(
        "nqr/v1/decision/**", lambda s: heard.append(protocol.decode(bytes(s.payload.to_bytes())))
    )
    # The test hook holds the matcher between storing its first decision and handing it
    # out to be published: there the seeder is killed.
    run.start_seeder(env={"NQR_SEEDER_PAUSE_AFTER_STORE_MS": "600000"})
    for g in run.growers:
        run.start_grower(g)
    try:
        run.feed_seeding()
        run.feed_growing(0)
        _wait(lambda: run.decisions(), 180, "a decision stored")
        stored = run.decisions()[0]["raft"]
        time.sleep(1.0)
        assert heard == [], "published while it should be held"
        run.stop(run.seeder, sig=9)
        run.start_seeder()
        _wait(lambda: any(h["raft"] == stored for h in heard), 60, "the stored decision, published after the restart")
        expected = run.expected_queries()
        _wait(lambda: run.status().get("decisions", 0) >= expected, 180, "every decision")
        time.sleep(3.0)
        rafts = [h["raft"] for h in heard]
        assert rafts.count(stored) == 1 and len(rafts) == len(set(rafts)) == expected, rafts
    finally:
        listener.close()
        run.stop_all()


def test_a_restarted_grower_sends_nothing_again_and_keeps_its_capture_numbers(tmp_path):
    d = tmp_path / "farm"
    farm.generate(config.preset("easy", growers=1, captures=2, seed=13), d, workers=1, progress=False)
    run = FarmRun(Farm.open(d), tmp_path / "robots", _free_port(), profile=PROFILE)
    run.layout()
    (g,) = run.growers
    codes: list[dict] = []
    run.start_router()
    time.sleep(0.5)
    listener = _listener(run.port, [])
    listener.declare_subscriber(
        f"nqr/v1/codes/{g}", lambda s: codes.append(protocol.decode(bytes(s.payload.to_bytes())))
    )
    run.start_grower(g)
    try:
        _wait(lambda: run.status(g), 60, "the grower to start")
        run.feed_growing(0)
        run.feed_growing(1)
        _wait(lambda: len(codes) >= 2, 60, "both captures' codes")
        # A file not named by number takes the next number.
        camera = run.robot_dir(g) / "camera"
        shutil.copyfile(camera / "0001.jpg", camera / ".late.part")
        os.replace(camera / ".late.part", camera / "late.jpg")
        _wait(lambda: len(codes) >= 3, 60, "the late capture's codes")
        assert sorted(c["codes"][0]["capture"] for c in codes) == [0, 1, 2], codes
        model = protocol.model_id(json.loads((Path(run.models) / "manifest.json").read_text()))
        slots = [c["slot"] for c in codes[-1]["codes"]]
        ask = protocol.encode_request(model, "S00", g, [(s, 2, 1, 16) for s in slots] + [(s, 0, 3, 128) for s in slots])

        def kept() -> tuple[list, list]:
            """Further-pass codes and every growth message the grower serves."""
            further = [protocol.decode(bytes(r.ok.payload.to_bytes())) for r in listener.get(
                f"nqr/v1/request/{g}", payload=ask, timeout=10) if r.ok is not None]  # fmt: skip
            growth = [protocol.decode(bytes(r.ok.payload.to_bytes())) for r in listener.get(
                f"nqr/v1/growth/{g}", timeout=10) if r.ok is not None]  # fmt: skip
            codes = sorted((c for m in further for c in m["codes"]), key=lambda c: (c["capture"], c["pass"], c["slot"]))
            return codes, sorted(growth, key=lambda m: (m["capture"], m["slot"]))

        before = kept()
        assert len(before[0]) == 2 * len(slots) and before[1], before
        for _ in range(2):
            run.stop(g)
            run.start_grower(g)
            _wait(lambda: run.status(g).get("captures_replayed", 0) >= 3, 60, "the captures replayed")
            time.sleep(1.0)
            assert len(codes) == 3, "a restart sent codes again"
            # Nothing encoded again, and the same further passes and growth served.
            assert run.status(g)["captures"] == 0, run.status(g)
            after = kept()
            assert after[0] == before[0], "further passes differ"
            assert after[1] == before[1], "growth differs"
        # A new capture after the restarts gets the next number.
        shutil.copyfile(camera / "0001.jpg", camera / ".later.part")
        os.replace(camera / ".later.part", camera / "later.jpg")
        _wait(lambda: len(codes) >= 4, 60, "the next capture's codes")
        assert codes[-1]["codes"][0]["capture"] == 3, codes[-1]
    finally:
        listener.close()
        exits = run.stop_all()
    assert all(c in (0, None) for c in exits.values()), exits
