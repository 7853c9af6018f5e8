"""The farm network's access control, from outside: robots authenticate with the
passwords `nqr-seeder credentials` made, and the router (its router.json5) lets each
say only what its role allows. Python's eclipse-zenoh client plays every robot."""

import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest
import zenoh
from test_farm_over_zenoh import _free_port, _wait

from nqr_train.farmrun import PROFILE, binary


def _session(port: int, creds=None, user: str | None = None, password: str | None = None):
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    c.insert_json5("scouting/multicast/enabled", "false")
    if user is not None:
        pw = password if password is not None else (creds / f"{user}.password").read_text().strip()
        c.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        c.insert_json5("transport/auth/usrpwd/password", json.dumps(pw))
    return zenoh.open(c)


@pytest.fixture(params=["nqr-seeder", "zenohd"])
def router(tmp_path, request):
    """A router on loopback that enforces the farm's credentials: the project's or the
    official `zenohd` (`cargo install --locked zenohd@1.10.2`), from the same router.json5."""
    zenohd = shutil.which("zenohd") or shutil.which(str(Path.home() / ".cargo" / "bin" / "zenohd"))
    if request.param == "zenohd" and zenohd is None:
        if os.environ.get("CI"):  # scripts/setup builds it: CI must not pass without these tests
            pytest.fail("zenohd is not installed: scripts/setup builds it (cargo install --locked zenohd@1.10.2)")
        pytest.skip("zenohd is not installed (scripts/setup, or cargo install --locked zenohd@1.10.2)")
    creds = tmp_path / "credentials"
    port = _free_port()
    cli = [binary("nqr-seeder", PROFILE), "credentials", "--dir", creds]
    subprocess.run([*cli, "init", "--listen", f"tcp/127.0.0.1:{port}"], check=True, capture_output=True)
    for name, role in [
        ("G001", "grower"),
        ("G007", "grower"),
        ("S00", "seeder"),
        ("S01", "seeder"),
        ("T00", "observer"),
    ]:
        subprocess.run([*cli, "add", name, "--role", role], check=True, capture_output=True)
    log = open(tmp_path / "router.log", "wb")  # noqa: SIM115 (closed below)
    cmd = (
        [binary("nqr-seeder", PROFILE), "router", "--config", creds / "router.json5"]
        if request.param == "nqr-seeder"
        else [zenohd, "-c", creds / "router.json5"]
    )
    p = subprocess.Popen([str(a) for a in cmd], stdout=log, stderr=log)
    time.sleep(1.0)
    try:
        yield port, creds
    finally:
        p.terminate()
        p.wait(10)
        log.close()


def test_each_robot_says_only_what_its_role_allows(router):
    port, creds = router
    heard: list[str] = []
    decided: list[str] = []
    seeder = _session(port, creds, "S00")
    for k in ("nqr/v1/announce/*", "nqr/v1/codes/*", "nqr/v1/growth/*"):
        seeder.declare_subscriber(k, lambda s: heard.append(str(s.key_expr)))
    observer = _session(port, creds, "T00")
    observer.declare_subscriber("nqr/v1/decision/**", lambda s: decided.append(str(s.key_expr)))
    grower = _session(port, creds, "G001")
    # Another grower listening (its own session: a session hears its own puts locally).
    other_grower = _session(port, creds, "G007")
    spy: list[str] = []
    other_grower.declare_subscriber("nqr/v1/announce/*", lambda s: spy.append(str(s.key_expr)))
    time.sleep(1.0)

    grower.put("nqr/v1/announce/G001", b"own")  # the control: a grower's own key
    grower.put("nqr/v1/announce/G007", b"pretending")
    grower.put("nqr/v1/codes/G007", b"pretending")
    grower.put("nqr/v1/decision/S00/x", b"pretending")
    other_seeder = _session(port, creds, "S01")
    time.sleep(0.5)
    other_seeder.put("nqr/v1/announce/G007", b"pretending")
    other_seeder.put("nqr/v1/decision/S00/y", b"pretending")
    other_seeder.put("nqr/v1/decision/S01/y", b"own")  # the control: a seeder's own decisions
    _wait(lambda: heard and decided, 10, "the robots' own messages")
    time.sleep(1.0)
    assert heard == ["nqr/v1/announce/G001"], heard
    assert decided == ["nqr/v1/decision/S01/y"], decided
    assert spy == [], "a grower heard another robot's announcement"
    # A grower asks nothing of others: no grower answers for G007 here, and the query is refused.
    assert [r for r in grower.get("nqr/v1/decision/**", timeout=2.0) if r.ok is not None] == []
    for s in (seeder, observer, grower, other_grower, other_seeder):
        s.close()


@pytest.mark.parametrize("who", ["nobody", "wrong password", "unknown robot"])
def test_an_unauthenticated_client_gets_nothing_in(router, who):
    port, creds = router
    heard: list[str] = []
    seeder = _session(port, creds, "S00")
    seeder.declare_subscriber("nqr/v1/announce/*", lambda s: heard.append(str(s.key_expr)))
    time.sleep(0.5)
    user, password = {
        "nobody": (None, None),
        "wrong password": ("G001", "0" * 48),
        "unknown robot": ("G999", "0" * 48),
    }[who]
    try:
        intruder = _session(port, user=user, password=password)
    except zenoh.ZError:
        intruder = None  # refused at the door: the expected outcome
    if intruder is not None:
        intruder.put("nqr/v1/announce/G001", b"intruder")
        assert [r for r in intruder.get("nqr/v1/**", timeout=2.0) if r.ok is not None] == []
        intruder.close()
    time.sleep(1.0)
    assert heard == [], heard
    seeder.close()
