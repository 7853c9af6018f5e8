"""Run a simulated farm through the real daemons on loopback (`scripts/demo`, tests/).

Lays out one directory per robot (camera folder, config), starts a Zenoh router
(`nqr-seeder router`), one `nqr-grower` process per grower and an `nqr-seeder`, all
clients of the router through a byte-counting TCP relay (so the figures include Zenoh's
own framing), feeds them the farm's captures the way camera software would (write under
a temporary name, rename; file time = capture time), and scores the seeder's decisions
against the simulator's truth.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np

from .dataset import Farm
from .figures import mean, pct
from .sim import config as sim_config
from .sim.farm import grower_camera, grower_name, slot_centres_px

ROOT = Path(__file__).resolve().parents[2]
# The build the tests run: scripts/test builds the workspace once, in release.
PROFILE = os.environ.get("NQR_PROFILE", "release")


def binary(name: str, profile: str = "release") -> Path:
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    p = target / profile / name
    if not p.is_file():
        flag = "--release " if profile == "release" else ""
        raise FileNotFoundError(f"{p} missing: build it first (cargo build {flag}-p {name})")
    return p


def _toml_list(v: list[str]) -> str:
    return "[" + ", ".join(json.dumps(x) for x in v) + "]"


def bench_centres(farm: Farm, growers: list[str]) -> dict[str, list[list[float]]]:
    """Each grower's slot centres in its raw image, row-major: what an installer measures
    once per bench (`nqr-grower layout`). Where the simulator drew the grower's camera (the
    farm's calibration is the one the current simulator makes), the slots' centres seen
    through it; otherwise the labelled rafts' centres, averaged per slot, where every slot
    of the grower holds a labelled raft in some capture."""
    out, rest = {}, list(growers)
    params = farm.root / "truth" / "params.json"
    if params.exists():
        try:
            cfg = sim_config.FarmConfig(**json.loads(params.read_text())["config"])
        except TypeError:  # drawn by a simulator with other settings
            cfg = None
        for g in growers if cfg else []:
            i = int(g[1:]) if g[:1] == "G" and g[1:].isdigit() else -1
            if 0 <= i < cfg.growers and grower_name(i) == g and _same_camera(grower_camera(cfg, i), farm.camera(g)):
                out[g] = np.round(slot_centres_px(cfg, i), 2).tolist()
                rest.remove(g)
    if not rest:
        return out
    slots = farm.meta["bench"]["rows"] * farm.meta["bench"]["cols"]
    seen: dict[str, dict[int, list]] = {g: {} for g in rest}
    for lab in farm.growing_labels():
        for r in lab["rafts"] if lab["robot"] in seen else []:
            seen[lab["robot"]].setdefault(r["slot"], []).append(np.mean(r["vertices"], axis=0))
    for g, by_slot in seen.items():
        missing = sorted(set(range(slots)) - set(by_slot))
        if missing:
            raise ValueError(f"{farm.root}: grower {g}'s slots {missing} hold no labelled raft, so where they lie "
                             "in its image is unknown (label a capture of its full bench)")  # fmt: skip
        out[g] = [np.round(np.mean(by_slot[k], axis=0), 2).tolist() for k in range(slots)]
    return out


def _same_camera(cam, calibration: dict) -> bool:
    mine = cam.calibration()
    return mine["model"] == calibration["model"] and all(
        np.allclose(mine[k], calibration[k], rtol=0, atol=1e-9) for k in ("width", "height", "K", "dist")
    )


class Relay:
    """TCP relay on 127.0.0.1 counting the bytes in each direction (a thread with its own loop)."""

    def __init__(self, listen_port: int, target_port: int):
        self.listen_port, self.target_port = listen_port, target_port
        self.up = 0  # client -> router
        self.down = 0  # router -> client
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        self._ready.wait(10)

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._loop.run_until_complete(self._serve())

    async def _pipe(self, r: asyncio.StreamReader, w: asyncio.StreamWriter, up: bool) -> None:
        try:
            while data := await r.read(65536):
                if up:
                    self.up += len(data)
                else:
                    self.down += len(data)
                w.write(data)
                await w.drain()
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            w.close()

    async def _handle(self, cr: asyncio.StreamReader, cw: asyncio.StreamWriter) -> None:
        try:
            tr, tw = await asyncio.open_connection("127.0.0.1", self.target_port)
        except OSError:
            cw.close()
            return
        await asyncio.gather(self._pipe(cr, tw, True), self._pipe(tr, cw, False))

    async def _serve(self) -> None:
        self._server = await asyncio.start_server(self._handle, "127.0.0.1", self.listen_port)
        self._ready.set()
        try:
            async with self._server:
                await self._server.serve_forever()
        except asyncio.CancelledError:
            pass

    def close(self) -> None:
        self._loop.call_soon_threadsafe(self._server.close)


@dataclass
class FarmRun:
    """One simulated farm's robots on this machine."""

    farm: Farm
    work: Path
    port: int
    growers: list[str] = field(default_factory=list)
    seeders: list[str] = field(default_factory=list)  # default: every seeder of the farm
    models: Path = ROOT / "models"
    profile: str = "release"
    settle_s: float = 3.0
    # The seeder's policy.max_distance: a best grow raft farther than this is "no match".
    max_distance: float = 1.25
    growth: bool = True  # growers publish growth series (off when measuring matching bytes)
    # Robots authenticate with passwords and the router enforces each one's access
    # (`nqr-seeder credentials`; docs/deploy.md, "Credentials and access").
    secure: bool = False
    # How to start a grower, before its arguments (default: this profile's nqr-grower);
    # e.g. an aarch64 build under scripts/run-aarch64.
    grower_command: list[str] = field(default_factory=list)
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)
    relay: Relay | None = None

    @property
    def seeder(self) -> str:
        """The first seeder (the only one on most farms)."""
        return self.seeders[0]

    @property
    def router_endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    @property
    def client_endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port + 1}"

    def robot_dir(self, name: str) -> Path:
        return self.work / name

    def layout(self) -> None:
        """Directories and configs for the router, every grower and the seeder."""
        if not self.growers:
            self.growers = [r["name"] for r in self.farm.meta["robots"] if r["role"] == "grower"]
        if not self.seeders:
            self.seeders = [r["name"] for r in self.farm.meta["robots"] if r["role"] == "seeder"]
        bench = self.farm.meta["bench"]
        centres = bench_centres(self.farm, self.growers)
        (self.work / "logs").mkdir(parents=True, exist_ok=True)
        if self.secure:
            self._credentials("init", "--listen", self.router_endpoint)
            for g in self.growers:
                self._credentials("add", g, "--role", "grower")
            for name in self.seeders:
                self._credentials("add", name, "--role", "seeder")
        net = f'[network]\nmode = "client"\nconnect = {_toml_list([self.client_endpoint])}\n'
        for g in self.growers:
            d = self.robot_dir(g)
            (d / "camera").mkdir(parents=True, exist_ok=True)
            shutil.copy(self.farm.root / "cameras" / f"{g}.json", d / "camera.json")
            (d / "grower.toml").write_text(
                f'bench = "{g}"\ncamera_dir = "{d / "camera"}"\ncalibration = "{d / "camera.json"}"\n'
                f'models = "{self.models}"\nstatus_file = "{d / "status.json"}"\nstate_file = "{d / "state"}"\n'
                f'format = "int8"\nthreads = 1\npoll_ms = 200\nannounce_every_s = 30\n'
                f"publish_growth = {'true' if self.growth else 'false'}\n"
                # Simulated captures carry the farm's dates, months before this clock.
                "quiet_camera_hours = 1000000.0\n"
                f"[bench_layout]\nrows = {bench['rows']}\ncols = {bench['cols']}\ncentres_px = {centres[g]}\n"
                + net
                + self._password(g)
            )
        for name in self.seeders:
            self._layout_seeder(name, net)

    def _layout_seeder(self, name: str, net: str) -> None:
        d = self.robot_dir(name)
        (d / "camera").mkdir(parents=True, exist_ok=True)
        shutil.copy(self.farm.root / "cameras" / f"{name}.json", d / "camera.json")
        (d / "seeder.toml").write_text(
            f'seeder = "{name}"\ncamera_dir = "{d / "camera"}"\ncalibration = "{d / "camera.json"}"\n'
            f'models = "{self.models}"\ndatabase = "{d / "seeder.sqlite"}"\nstatus_file = "{d / "status.json"}"\n'
            f'page_file = "{d / "seeder.html"}"\nformat = "int8"\nthreads = 2\npoll_ms = 200\n'
            f"[policy]\nalpha = 0.2\npasses_16 = 10\npasses_128 = 10\ngermination_days = [3.0, 30.0]\n"
            f"contention = 0.15\nmax_distance = {self.max_distance}\nsettle_s = {self.settle_s}\n"
            "request_timeout_ms = 3000\n" + net + self._password(name)
        )

    @property
    def credentials(self) -> Path:
        return self.work / "credentials"

    def _credentials(self, *args: str) -> None:
        cmd = [binary("nqr-seeder", self.profile), "credentials", "--dir", self.credentials, *args]
        subprocess.run([str(a) for a in cmd], check=True, capture_output=True)

    def _password(self, name: str) -> str:
        """The [network] line of a robot's password file (secure farms only)."""
        return f'password_file = "{self.credentials / f"{name}.password"}"\n' if self.secure else ""

    def _start(self, name: str, args: list, env: dict | None = None) -> None:
        log = open(self.work / "logs" / f"{name}.log", "ab")  # noqa: SIM115 (closed with the process)
        env = {**os.environ, "NQR_LOG": os.environ.get("NQR_LOG", "info"), **(env or {})}
        self.procs[name] = subprocess.Popen([str(a) for a in args], stdout=log, stderr=log, env=env)

    def start_router(self) -> None:
        how = ["--config", self.credentials / "router.json5"] if self.secure else ["--listen", self.router_endpoint]
        self._start("router", [binary("nqr-seeder", self.profile), "router", *how])
        if self.relay is None:
            self.relay = Relay(self.port + 1, self.port)

    def start_grower(self, g: str) -> None:
        exe = self.grower_command or [binary("nqr-grower", self.profile)]
        self._start(g, [*exe, "run", "--config", self.robot_dir(g) / "grower.toml"])

    def start_seeder(self, name: str | None = None, env: dict | None = None) -> None:
        name = name or self.seeder
        d = self.robot_dir(name)
        self._start(name, [binary("nqr-seeder", self.profile), "run", "--config", d / "seeder.toml"], env)

    def start(self) -> None:
        self.start_router()
        time.sleep(0.5)
        for name in self.seeders:
            self.start_seeder(name)
        for g in self.growers:
            self.start_grower(g)

    def wire_bytes(self) -> int:
        """Bytes the robots sent towards the router (each message once, Zenoh framing included)."""
        return self.relay.up if self.relay else 0

    def wait_sessions(self, quiet_s: float = 2.0, timeout: float = 60) -> int:
        """Wait until every robot has connected and the traffic of opening sessions has
        died down (no byte for `quiet_s`); the bytes that took."""
        t0, last, since = time.time(), -1, time.time()
        while time.time() - t0 < timeout:
            n = self.wire_bytes()
            if n != last:
                last, since = n, time.time()
            elif n > 0 and time.time() - since >= quiet_s:
                break
            time.sleep(0.1)
        return last

    def stop(self, name: str, sig: int = signal.SIGTERM, timeout: float = 20) -> int | None:
        p = self.procs.pop(name, None)
        if p is None:
            return None
        p.send_signal(sig)
        try:
            return p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            return p.wait()

    def stop_all(self) -> dict[str, int | None]:
        codes = {n: self.stop(n) for n in [g for g in self.growers if g in self.procs] + self.seeders}
        codes["router"] = self.stop("router")
        if self.relay:
            self.relay.close()
        return codes

    # ---- feeding ---------------------------------------------------------------------------

    @staticmethod
    def _drop(src: Path, dst_dir: Path, when: str) -> None:
        """Copy like camera software: temporary name, then rename; file time = capture time."""
        tmp = dst_dir / f".{src.name}.part"
        shutil.copyfile(src, tmp)
        t = datetime.fromisoformat(when.replace("Z", "+00:00")).timestamp()
        os.utime(tmp, (t, t))
        os.replace(tmp, dst_dir / src.name)

    def feed_seeding(self) -> int:
        caps = [c for c in self.farm.meta["captures"] if c["robot"] in self.seeders]
        for c in caps:
            self._drop(self.farm.root / c["image"], self.robot_dir(c["robot"]) / "camera", c["time"])
        return len(caps)

    def feed_growing(self, capture: int = 0) -> int:
        n = 0
        for c in self.farm.meta["captures"]:
            name = Path(c["image"]).stem
            if c["robot"] in self.growers and name.isdigit() and int(name) == capture:
                self._drop(self.farm.root / c["image"], self.robot_dir(c["robot"]) / "camera", c["time"])
                n += 1
        return n

    # ---- watching and scoring ---------------------------------------------------------------

    def status(self, name: str | None = None) -> dict:
        """A running seeder's or grower's status file ({} until the current process has written one)."""
        name = name or self.seeder
        try:
            st = json.loads((self.robot_dir(name) / "status.json").read_text())
        except (OSError, json.JSONDecodeError):
            return {}
        p = self.procs.get(name)
        return st if p is None or st.get("pid") == p.pid else {}

    def decisions(self, name: str | None = None) -> list[dict]:
        """One seeder's decisions, or (no name) every seeder's."""
        if name is None:
            return [d for s in self.seeders for d in self.decisions(s)]
        db = self.robot_dir(name) / "seeder.sqlite"
        if not db.exists():
            return []
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
        try:
            rows = con.execute(
                "SELECT raft, matched, grower, slot, distance, margin, passes, ranking FROM decisions"
            ).fetchall()
        except sqlite3.OperationalError:
            return []
        finally:
            con.close()
        keys = ("raft", "matched", "grower", "slot", "distance", "margin", "passes", "ranking")
        out = [dict(zip(keys, r, strict=True)) for r in rows]
        for d in out:
            d["ranking"] = json.loads(d["ranking"] or "[]")
        return out

    def expected_queries(self) -> int:
        """Seeding rafts whose grow raft is on one of the running growers' benches."""
        return len([p for p in self.farm.correspondence()["pairs"] if p["grower"] in self.growers])

    def score(self) -> dict:
        truth = {p["seeding"]: f"{p['grower']}/{p['slot']}" for p in self.farm.correspondence()["pairs"]}
        dec = [d for d in self.decisions() if d["raft"] in truth and truth[d["raft"]].split("/")[0] in self.growers]
        n = self.expected_queries()

        def rank(d: dict) -> int | None:
            names = [f"{g}/{s}" for g, s, _ in d["ranking"]]
            return names.index(truth[d["raft"]]) if truth[d["raft"]] in names else None

        r = [rank(d) for d in dec]
        top1 = sum(1 for d in dec if d["matched"] and f"{d['grower']}/{d['slot']}" == truth[d["raft"]])
        top3 = sum(1 for x in r if x is not None and x < 3)
        return {
            "queries": self.expected_queries(),
            "decisions": len(dec),
            "top1": pct(top1, n),
            "top3": pct(top3, n),
            "mean_passes": mean([d["passes"] for d in dec], 2),
        }


def _fmt_bytes(n: float) -> str:
    return f"{n / 1e6:.2f} MB" if n >= 1e6 else f"{n / 1e3:.1f} KB"


def demo(farm_dir: Path, out: Path, port: int = 17500, timeout: float = 240, profile: str = "release") -> dict:
    """The README's main run: every grower and the seeder of `farm_dir` over Zenoh on loopback."""
    farm = Farm.open(farm_dir)
    work = out / "robots"
    shutil.rmtree(work, ignore_errors=True)
    # Matching traffic only: growth series (2.4 KB per raft and capture) are measured
    # on their own (docs/results.md, "Seed position and growth").
    run = FarmRun(farm, work, port, profile=profile, growth=False)
    run.layout()
    print(
        f"robots: {len(run.growers)} growers + seeder {run.seeder}, router {run.router_endpoint}; "
        f"logs in {work / 'logs'}\n"
        "an open router on loopback: no credentials, unlike a farm's (docs/deploy.md, 'Credentials and access')"
    )
    run.start()
    try:
        setup = run.wait_sessions()  # every robot connected, nothing to say yet
        t0 = time.time()
        n_seed = run.feed_seeding()
        n_bench = run.feed_growing(0)
        expected = run.expected_queries()
        print(f"fed {n_seed} seeding images and {n_bench} bench images; {expected} seeding rafts to match")
        last = None
        done_at = complete_at = None
        while time.time() - t0 < timeout:
            st = run.status()
            dec = st.get("decisions", 0)
            line = (
                f"  {time.time() - t0:5.1f} s  seeding images {st.get('seeding_images', 0)}/{n_seed}  "
                f"grow rafts heard {st.get('candidates', 0)}  decisions {dec}/{expected}  "
                f"received {_fmt_bytes(st.get('bytes_received', 0))}"
            )
            if line.split("s ", 1)[1] != last:
                print(line, flush=True)
                last = line.split("s ", 1)[1]
            dead = [n for n, p in run.procs.items() if p.poll() is not None]
            if dead:
                for n in dead:
                    tail = (work / "logs" / f"{n}.log").read_text(errors="replace").strip().splitlines()[-3:]
                    print(f"{n} exited with {run.procs[n].returncode}: " + " | ".join(tail))
                break
            # Every raft with a grow raft decided, and the others decided too ("no match")
            # or left open for 10 s (seeded after every capture: nothing in their window).
            if run.score()["decisions"] >= expected:
                complete_at = complete_at or time.time()
                if st.get("open", 1) == 0 or time.time() - complete_at > 10:
                    done_at = time.time() if st.get("open", 1) == 0 else complete_at
                    break
            time.sleep(1.0)
        seconds = (done_at or time.time()) - t0
    finally:
        codes = run.stop_all()
    st = run.status()
    res = run.score()
    grow_rafts = max(st.get("candidates", 0), 1)
    wire = run.wire_bytes()
    relayed = run.relay.down if run.relay else 0
    payload = st.get("bytes_received", 0) + st.get("bytes_sent", 0)
    central = sum(
        (farm.root / c["image"]).stat().st_size
        for c in farm.meta["captures"]
        if c["robot"] in run.growers and Path(c["image"]).stem == "0000"
    )
    res.update(
        growers=len(run.growers),
        grow_rafts=st.get("candidates", 0),
        bytes_total=wire,
        bytes_sessions=setup,
        bytes_router_to_robots=relayed,
        bytes_payload=payload,
        bytes_per_grow_raft=round((wire - setup) / grow_rafts, 1),
        wire_bytes_per_grow_raft_with_sessions=round(wire / grow_rafts, 1),
        payload_bytes_per_grow_raft=round(payload / grow_rafts, 1),
        bytes_per_decision=round((wire - setup) / max(res["decisions"], 1), 1),
        bytes_centralized=central,
        seconds=round(seconds, 1),
        finished=done_at is not None,
        exit_codes=codes,
        seeder=st,
    )
    return res


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m nqr_train.farmrun", description=__doc__)
    p.add_argument(
        "--data",
        type=Path,
        required=True,
        help="a simulated farm, or any with its pairs (truth/correspondence.json) and every bench slot labelled",
    )
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--port", type=int, default=17500)
    p.add_argument("--timeout", type=float, default=240)
    a = p.parse_args(argv)
    res = demo(a.data, a.out, a.port, a.timeout)
    path = a.out / "demo.json"
    path.write_text(json.dumps(res, indent=2) + "\n")
    print()
    print(
        f"decisions: {res['decisions']} of {res['queries']} seeding rafts; top-1 {res['top1']}%, top-3 {res['top3']}%"
    )
    print(
        f"sent by the robots: {_fmt_bytes(res['bytes_total'])} in all (Zenoh framing included; "
        f"{_fmt_bytes(res['bytes_sessions'])} of it opening {res['growers'] + 1} sessions), "
        f"{res['bytes_per_grow_raft']:.0f} bytes per grow raft for the matching "
        f"({res['payload_bytes_per_grow_raft']:.0f} of payload); "
        f"sending every bench image to one computer: {_fmt_bytes(res['bytes_centralized'])} "
        f"({res['bytes_centralized'] / max(res['bytes_total'], 1):.0f}x more)"
    )
    print(f"passes per decision: {res['mean_passes']}; first capture to last decision: {res['seconds']} s")
    print(f"figures: {path}")
    return 0 if res["finished"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
