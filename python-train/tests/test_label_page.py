"""The labelling page in a real headless browser (Debian's chromium, driven by chromedriver
over the W3C WebDriver protocol): clicks on the image become the farm's labels."""

import json
import shutil
import socket
import subprocess
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from nqr_train import label
from nqr_train.dataset import Farm
from nqr_train.evaluate import Models

ELEMENT = "element-6066-11e4-a52e-4f735466cecf"
MODELS = Path(__file__).resolve().parents[2] / "models"  # the W3C key of an element reference
CHROMIUM, DRIVER = shutil.which("chromium"), shutil.which("chromedriver")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Browser:
    """Just enough WebDriver: one session, find, click, type, pointer actions, run script."""

    def __init__(self):
        self.port = _free_port()
        self.proc = subprocess.Popen([DRIVER, f"--port={self.port}", "--allowed-ips=127.0.0.1"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
        t0 = time.time()
        while True:
            try:
                if self._call("GET", "/status")["ready"]:
                    break
            except OSError:
                pass
            if time.time() - t0 > 20:
                raise AssertionError("chromedriver did not start")
            time.sleep(0.2)
        opts = {"binary": CHROMIUM, "args": ["--headless=new", "--no-sandbox", "--disable-gpu",
                                             "--disable-dev-shm-usage", "--window-size=2200,1300"]}  # fmt: skip
        caps = {"capabilities": {"alwaysMatch": {"browserName": "chrome", "goog:chromeOptions": opts}}}
        self.session = self._call("POST", "/session", caps)["sessionId"]

    def _call(self, method: str, path: str, body=None):
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(f"http://127.0.0.1:{self.port}{path}", data=data, method=method)
        req.add_header("Content-Type", "application/json")
        try:
            with urllib.request.urlopen(req, timeout=60) as r:
                return json.loads(r.read())["value"]
        except urllib.error.HTTPError as e:
            raise AssertionError(f"webdriver {method} {path}: {e.read()[:500]!r}") from None

    def do(self, method: str, path: str, body=None):
        return self._call(method, f"/session/{self.session}{path}", body)

    def find(self, css: str) -> str:
        v = self.do("POST", "/element", {"using": "css selector", "value": css})
        assert ELEMENT in v, (css, v)
        return v[ELEMENT]

    def click(self, css: str):
        self.do("POST", f"/element/{self.find(css)}/click", {})

    def script(self, js: str, *args):
        return self.do("POST", "/execute/sync", {"script": js, "args": list(args)})

    def click_at(self, css: str, points: list[tuple[float, float]]):
        """Mouse clicks at CSS pixel offsets from an element's top-left corner."""
        el = self.find(css)
        w, h = self.script("const r = arguments[0].getBoundingClientRect(); return [r.width, r.height];",
                           {ELEMENT: el})  # fmt: skip
        acts = []
        for x, y in points:  # WebDriver's offsets count from the element's centre
            acts += [{"type": "pointerMove", "origin": {ELEMENT: el}, "x": round(x - w / 2), "y": round(y - h / 2)},
                     {"type": "pointerDown", "button": 0}, {"type": "pointerUp", "button": 0}]  # fmt: skip
        mouse = {"type": "pointer", "id": "mouse", "parameters": {"pointerType": "mouse"}, "actions": acts}
        self.do("POST", "/actions", {"actions": [mouse]})

    def keys(self, *keys: str):
        """Key presses to the focused element (the page), each down then up."""
        acts = [a for k in keys for a in ({"type": "keyDown", "value": k}, {"type": "keyUp", "value": k})]
        self.do("POST", "/actions", {"actions": [{"type": "key", "id": "keyboard", "actions": acts}]})

    def wait(self, js: str, what: str, timeout: float = 20):
        t0 = time.time()
        while time.time() - t0 < timeout:
            v = self.script(js)
            if v:
                return v
            time.sleep(0.2)
        raise AssertionError(f"timed out waiting for {what}")

    def close(self):
        try:
            self.do("DELETE", "")
        finally:
            self.proc.terminate()
            self.proc.wait(10)


@pytest.fixture(params=[None], ids=["no models"])
def page(request, small_farm, tmp_path):
    if not (CHROMIUM and DRIVER):
        pytest.fail("chromium and chromedriver are not installed: run scripts/setup")
    from test_label import _unlabelled_copy

    farm = Farm.open(_unlabelled_copy(small_farm, tmp_path / "farm"))
    lab = label.Labeller(farm, 0.375, request.param and Models(request.param))
    srv = label.serve(lab, "127.0.0.1", 0)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    b = Browser()
    try:
        yield lab, f"http://127.0.0.1:{srv.server_address[1]}/", b
    finally:
        b.close()
        srv.shutdown()
        srv.server_close()


def test_clicks_on_the_page_become_the_farm_s_labels(small_farm, page):
    from test_label import _close_raft

    lab, url, b = page
    truth = Farm.open(small_farm)
    rows, cols = truth.rows, truth.cols
    b.do("POST", "/url", {"url": url})
    first = lab.suggested()[0]
    b.wait(f"return document.getElementById('name').textContent === {json.dumps(first)}", "the first image to open")
    b.wait("const c = document.getElementById('canvas'); return c.width > 0", "the image to load")
    # A bench: two of its rafts, four clicks each (at zoom 1, a CSS pixel is an image pixel),
    # the second raft's slot typed in.
    bench = next(g for g in truth.growing_labels() if len(g["rafts"]) >= 2)
    b.click(f'#list div[data-image="{bench["image"]}"]')
    b.wait(f"return document.getElementById('name').textContent === {json.dumps(bench['image'])}", "the bench")
    b.wait("const c = document.getElementById('canvas'); return c.width > 0", "the bench image to load")
    two = bench["rafts"][:2]
    clicks = [tuple(np.asarray(p) + 0.5) for r in two for p in label.outer_corners(r["vertices"], rows, cols)]
    b.click_at("#canvas", clicks)
    b.wait("return document.querySelectorAll('#raftlist .raft').length === 2", "two rafts listed")
    slots = b.script("return [...document.querySelectorAll('#raftlist input.slot')]")
    for el, r in zip(slots, two, strict=True):
        e = el[ELEMENT]
        b.do("POST", f"/element/{e}/clear", {})
        b.do("POST", f"/element/{e}/value", {"text": str(r["slot"])})
    b.click("#save")
    b.wait("return document.getElementById('msg').textContent.startsWith('saved 2')", "the save")
    (g,) = Farm.open(lab.farm.root).growing_labels()
    assert g["image"] == bench["image"] and [r["slot"] for r in g["rafts"]] == sorted(r["slot"] for r in two)
    by_slot = {r["slot"]: r for r in two}
    for r in g["rafts"]:
        # A click lands on a whole CSS pixel: half a pixel off at most, the grid follows.
        assert _close_raft(r, by_slot[r["slot"]]) < 1.5, r["slot"]
    assert b.script("return document.querySelector(`#list div.done`).dataset.image") == bench["image"]
    count = b.script("return document.getElementById('count').textContent")
    assert count == "labelled: 0/25 seeding, 1/25 bench images", count
    # A refused save says why on the page, and writes nothing.
    seed = truth.seeding_labels()[0]["image"]
    b.click(f'#list div[data-image="{seed}"]')
    b.wait(f"return document.getElementById('name').textContent === {json.dumps(seed)}", "the seeding image")
    b.wait("const c = document.getElementById('canvas'); return c.width > 0", "the seeding image to load")
    b.click_at("#canvas", [(100, 100), (300, 100), (500, 103), (700, 100)])  # nearly a line
    b.click("#save")
    b.wait("return document.getElementById('msg').textContent.includes('raft 0')", "the refusal")
    assert "convex" in b.script("return document.getElementById('msg').textContent")
    assert not (lab.farm.root / "labels" / "seeding.jsonl").exists()


@pytest.mark.parametrize("page", [MODELS], ids=["committed models"], indirect=True)
def test_an_unlabelled_image_opens_with_the_model_set_s_proposals(small_farm, page):
    lab, url, b = page
    b.do("POST", "/url", {"url": url})
    first = lab.suggested()[0]
    b.wait(f"return document.getElementById('name').textContent === {json.dumps(first)}", "the first image to open")
    b.wait("return document.getElementById('msg').textContent.includes('proposed')", "the proposals", timeout=60)
    n = len(next(x for x in [*Farm.open(small_farm).seeding_labels(), *Farm.open(small_farm).growing_labels()]
                 if x["image"] == first).get("rafts", [None]))  # fmt: skip
    assert b.script("return document.querySelectorAll('#raftlist .raft').length") == n
    b.click("#save")
    b.wait("return document.getElementById('msg').textContent.startsWith('saved')", "the save")
    assert first in lab.labelled()


def test_a_damaged_image_is_named_on_the_page(small_farm, page):
    lab, url, b = page
    first = lab.suggested()[0]
    assert first.startswith("seeding/"), first
    # The copy links whole folders to the shared test farm: link file by file instead.
    seeding = lab.farm.root / "seeding"
    src = seeding.resolve()
    seeding.unlink()
    for robot in src.iterdir():
        (seeding / robot.name).mkdir(parents=True)
        for f in robot.iterdir():
            (seeding / robot.name / f.name).symlink_to(f)
    target = lab.farm.root / first
    data = target.read_bytes()
    target.unlink()
    target.write_bytes(data[:200])  # cut short
    b.do("POST", "/url", {"url": url})
    b.wait("return document.getElementById('msg').textContent.includes('cannot read')", "the damaged image named")
    assert first in b.script("return document.getElementById('msg').textContent")


ESCAPE = "\ue00c"  # WebDriver's code for the Escape key


def test_undo_keys_and_unsaved_work_on_the_page(small_farm, page):
    from test_label import _close_raft

    lab, url, b = page
    truth = Farm.open(small_farm)
    b.do("POST", "/url", {"url": url})
    seed = lab.suggested()[0]
    assert seed.startswith("seeding/"), seed
    b.wait(f"return document.getElementById('name').textContent === {json.dumps(seed)}", "the first image to open")
    b.wait("const c = document.getElementById('canvas'); return c.width > 0", "the image to load")
    raft = next(s for s in truth.seeding_labels() if s["image"] == seed)
    corners = [tuple(np.asarray(p) + 0.5) for p in label.outer_corners(raft["vertices"], truth.rows, truth.cols)]
    n_rafts = "return document.querySelectorAll('#raftlist .raft').length"
    name = "return document.getElementById('name').textContent"
    msg = "return document.getElementById('msg').textContent"
    b.click_at("#canvas", [*corners, (20, 20)])  # the raft, then a stray click starts a second
    b.wait(n_rafts + " === 2", "the stray click's raft")
    b.keys("z")  # undo takes the stray click back, raft and all
    b.wait(n_rafts + " === 1", "the undo")
    b.click_at("#canvas", [(20, 20)])
    b.wait(n_rafts + " === 2", "the second stray click")
    b.keys(ESCAPE)  # drops the raft being clicked, not the finished one
    b.wait(n_rafts + " === 1", "Escape")
    assert "4/4" in b.script("return document.querySelector('#raftlist .raft').textContent")
    # Leaving unsaved work only warns the first time.
    b.keys("n")
    b.wait(msg + ".includes('unsaved changes')", "the unsaved warning")
    assert b.script(name) == seed
    assert not (lab.farm.root / "labels" / "seeding.jsonl").exists()
    b.keys("s")
    b.wait(msg + ".startsWith('saved 1')", "the save by key")
    (saved,) = Farm.open(lab.farm.root).seeding_labels()
    assert saved["image"] == seed and _close_raft(saved, raft) < 1.5
    b.click_at("#canvas", [(20, 20)])  # an edit after the warning and the save warns afresh
    b.keys("n")
    b.wait(msg + ".includes('unsaved changes')", "a fresh warning for a fresh edit")
    assert b.script(name) == seed
    b.keys("z")  # undone: nothing unsaved
    b.wait(n_rafts + " === 1", "the undo")
    b.keys("n")  # saved: leaves at once
    b.wait(name + f" !== {json.dumps(seed)}", "the next image")
    # And a second try to leave unsaved work goes: the clicks are dropped, nothing written.
    other = b.script(name)
    b.click_at("#canvas", [(20, 20)])
    b.keys("n")
    b.wait(msg + ".includes('unsaved changes')", "the warning on the next image")
    b.keys("n")
    b.wait(name + f" !== {json.dumps(other)}", "leaving on the second try")
    assert [s["image"] for s in Farm.open(lab.farm.root).seeding_labels()] == [seed]
    assert other not in lab.labelled()
