"""The local (one-machine) Zenoh profile is safe by default: the flight listens nowhere, the bridge and the
flight log in with a per-user credentials file (Zenoh user/password), and the flight checks the bridge's
signature on every pose.

Before: any local process steered the flight through Zenoh; `fly` listened on 127.0.0.1:7447 even with --sim;
a process that took 7447 first became the hub of both sides. Zenoh's user/password only lets the LISTENER check
the CONNECTOR (io/zenoh-transport/src/unicast/establishment/ext/auth/usrpwd.rs: the opener proves it knows the
password with an HMAC of the listener's nonce, and accepts any OpenAck), so the flight cannot check a listener
that way; the pose signature (mocap.wire.verify) is what lets it refuse a listener that is not the bridge.
"""

from __future__ import annotations

import json
import os
import socket
import stat
import threading
import time

import pytest
import zenoh

from mocap import credentials as cr
from mocap import wire
from mocap.bridge import Bridge
from mocap.pose_source import PoseSource
from mocap.zenoh_config import load_config
from sim.motive import SimulatedMotive
from test_mocap_helpers import free_port, wait_until, zenoh_endpoint

MOTIVE_ADDR = "127.0.0.10"
ADDR = "127.0.0.14"
Q = (0.0, 0.0, 0.0, 1.0)
TELLO = (1.0, 0.5, 1.0)


@pytest.fixture
def creds_file(tmp_path, monkeypatch):
    path = tmp_path / "cfg" / "tello-npe" / "zenoh-credentials"
    monkeypatch.setenv(cr.ENV, str(path))
    return path


def forged(frame=1 << 20, pos=(4.0, 4.0, 1.0)):
    return wire.encode_pose(wire.Pose("tello1", 99, frame, 0, pos, Q, wire.FLAG_TRACKING_VALID))


def bare_loopback(endpoint, mode):
    """The shipped loopback file as it is, without the credentials load_config adds, connecting to endpoint."""
    from mocap.zenoh_config import config_path

    cfg = zenoh.Config.from_file(str(config_path("loopback")))
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("listen/endpoints", "[]")
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return cfg


def try_open(cfg):
    try:
        return zenoh.open(cfg)
    except Exception:
        return None


def listening_ports() -> set[int]:
    """TCP ports this process listens on (from /proc: zenoh's sockets live in this process)."""
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            link = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    ports = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = open(table).read().splitlines()[1:]
        except OSError:
            continue
        for ln in lines:
            f = ln.split()
            if f[3] == "0A" and f[9] in inodes:
                ports.add(int(f[1].rsplit(":", 1)[1], 16))
    return ports


# --- the credentials file -----------------------------------------------------------------------------------------

def test_credentials_file_is_made_once_private(creds_file):
    assert not creds_file.exists()
    c = cr.load_or_create()
    assert c.path == creds_file and c.user == cr.USER and len(c.password) == 64
    assert stat.S_IMODE(creds_file.stat().st_mode) == 0o600
    assert stat.S_IMODE(creds_file.parent.stat().st_mode) == 0o700
    assert cr.load_or_create() == c                       # read again, not replaced
    assert len(c.pose_key) == 32 and c.password.encode() not in c.pose_key


def test_credentials_location(tmp_path, monkeypatch):
    monkeypatch.delenv(cr.ENV, raising=False)
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))
    assert cr.credentials_path() == tmp_path / "xdg" / "tello-npe" / "zenoh-credentials"
    monkeypatch.delenv("XDG_CONFIG_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cr.credentials_path() == tmp_path / "home" / ".config" / "tello-npe" / "zenoh-credentials"


def test_credentials_file_refused_when_others_can_read_it(creds_file):
    cr.load_or_create()
    os.chmod(creds_file, 0o644)
    with pytest.raises(cr.CredentialsError, match="chmod 600"):
        cr.load_or_create()
    os.chmod(creds_file, 0o600)
    link = creds_file.with_name("link")
    link.symlink_to(creds_file)
    with pytest.raises(cr.CredentialsError):
        cr.load_or_create(link)


def test_concurrent_first_use_gives_one_secret(creds_file):
    got, barrier = [], threading.Barrier(8)

    def make():
        barrier.wait()
        got.append(cr.load_or_create())

    threads = [threading.Thread(target=make) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(got) == 8 and len({c.password for c in got}) == 1
    assert [p.name for p in creds_file.parent.iterdir()] == [creds_file.name]   # no temporary left


# --- profiles ---------------------------------------------------------------------------------------------------------

def test_flight_profile_listens_nowhere(creds_file):
    cfg = load_config("loopback")
    assert json.loads(cfg.get_json("listen/endpoints")) == []
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(cfg.get_json("transport/auth/usrpwd/user")) == cr.USER
    bridge = load_config("loopback-bridge")
    assert json.loads(bridge.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(bridge.get_json("listen/exit_on_failure")) is True
    assert json.loads(bridge.get_json("connect/endpoints")) == []
    # what fly opens (--sim: the loopback profile with the twin bridge's endpoint to connect to)
    before = listening_ports()
    endpoint = zenoh_endpoint(ADDR)
    with PoseSource("loopback", connect=[endpoint]):
        time.sleep(0.3)
        assert listening_ports() - before == set()
    with PoseSource(None):
        time.sleep(0.3)
        assert listening_ports() - before == set()


def test_fly_sees_the_bridge_and_a_wrong_password_cannot_publish_to_it(creds_file):
    endpoint = f"tcp/{ADDR}:{free_port(ADDR)}"
    with SimulatedMotive(lambda: {"tello1": (TELLO, Q)}, address=MOTIVE_ADDR, rate_hz=120) as motive, \
            Bridge(MOTIVE_ADDR, command_port=motive.command_address[1], local_address=ADDR, data_port=0,
                   zenoh_listen=[endpoint], status_interval=0.2) as bridge, \
            PoseSource("loopback", connect=[endpoint]) as source:
        pose = source.wait_for("tello1", 5.0)
        assert pose is not None and pose.position == pytest.approx(TELLO)
        seen = []
        watch = source._session.declare_subscriber(
            wire.ALL_POSES, lambda s: seen.append(wire.decode_pose(s.payload.to_bytes()).id))
        opened = []
        try:
            for mode in ("peer", "client"):
                # a wrong password, and no credentials at all, in either mode
                wrong = bare_loopback(endpoint, mode)
                wrong.insert_json5("transport/auth/usrpwd", json.dumps(
                    {"user": cr.USER, "password": "not-the-password-0123456789"}))
                none = bare_loopback(endpoint, mode)
                for cfg in (wrong, none):
                    s = try_open(cfg)
                    if s is not None:              # a peer opens a session that keeps trying, with no link
                        opened.append(s)
                        time.sleep(0.3)
                        assert not s.info.peers_zid() and not s.info.routers_zid()
                        for i in range(20):
                            s.put(wire.pose_key("tello1"), forged((1 << 20) + i))
            # a session that logs in (the same user) in client mode: the bridge passes on no put of it
            # (access control), and the flight, which listens nowhere, cannot be reached directly
            same_user = load_config("loopback", connect=[endpoint])
            same_user.insert_json5("mode", '"client"')
            s = zenoh.open(same_user)
            opened.append(s)
            time.sleep(0.3)
            assert s.info.peers_zid() or s.info.routers_zid()
            for i in range(20):
                s.put(wire.pose_key("tello1"), forged())
                time.sleep(0.005)
            time.sleep(0.5)
            assert seen and 99 not in seen
            assert source.latest("tello1").id != 99 and source.forgeries == 0
            assert bridge.credentials is not None and bridge.credentials.path == creds_file
            assert wait_until(lambda: source.status is not None, 2.0) and source.status["signed"] is True
        finally:
            watch.undeclare()
            for s in opened:
                s.close()


def test_a_squatter_on_the_port_is_neither_joined_nor_believed(creds_file):
    """A process holds the bridge's endpoint first and accepts the flight (here a Zenoh listener given the
    dictionary, standing in for one that skips the check). The bridge refuses to start; the flight does connect
    (user/password does not let it check a listener) but refuses every pose the squatter puts: not signed with
    this user's key. The tracking of the body counts as lost and it is reported."""
    endpoint = f"tcp/{ADDR}:{free_port(ADDR)}"
    creds = cr.load_or_create()
    hub_cfg = load_config("loopback-bridge", listen=[endpoint], credentials=None)
    hub_cfg.insert_json5("transport/auth/usrpwd", json.dumps(
        {"user": "squatter", "password": "squatter-password-123", "dictionary_file": str(creds.path)}))
    hub_cfg.insert_json5("access_control/enabled", "false")
    hub = zenoh.open(hub_cfg)
    try:
        with SimulatedMotive(lambda: {"tello1": (TELLO, Q)}, address=MOTIVE_ADDR, rate_hz=120) as motive:
            with pytest.raises(RuntimeError, match="will not share it"):
                Bridge(MOTIVE_ADDR, command_port=motive.command_address[1], local_address=ADDR, data_port=0,
                       zenoh_listen=[endpoint]).start()
        with PoseSource("loopback", connect=[endpoint]) as source:
            assert wait_until(lambda: bool(hub.info.peers_zid()), 3.0), "the flight connects to the squatter"
            key = wire.pose_key("tello1")
            publisher = hub.declare_publisher(key)
            # Connected is not yet subscribed: a put before the flight's subscription reaches the squatter is
            # routed nowhere (seen under CI load), so wait for the match before counting refusals.
            assert wait_until(lambda: publisher.matching_status.matching, 3.0), "the flight subscribes"
            # unsigned, and signed with a key of the squatter's own
            for i in range(30):
                payload = forged(1000 + i, (1.0, 0.5 + 0.01 * i, 1.0))
                att = wire.attachment(b"squatter", key, payload, b"k" * 32 if i % 2 else None)
                publisher.put(payload, attachment=att)
                time.sleep(0.005)
            assert wait_until(lambda: source.unauthenticated >= 30, 3.0)
            assert source.latest("tello1") is None and source.is_stale("tello1")
            assert source.suspect("tello1")
            events = source.take_events()
            assert events and all("tello1" in e and "not signed" in e for e in events)
    finally:
        hub.close()


def test_bridge_command_needs_no_flag(creds_file):
    """`python -m mocap` and the flight's PoseSource find the same file by themselves (the env var only moves
    it for this test)."""
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(repo) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    endpoint = zenoh_endpoint(ADDR)
    with SimulatedMotive(lambda: {"tello1": (TELLO, Q)}, address=MOTIVE_ADDR, rate_hz=120) as motive:
        proc = subprocess.Popen([sys.executable, "-m", "mocap", "--server", MOTIVE_ADDR, "--command-port",
                                 str(motive.command_address[1]), "--local-address", ADDR, "--data-port", "0",
                                 "--zenoh-listen", endpoint, "--duration", "4", "--quiet"],
                                cwd=repo, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            with PoseSource("loopback", connect=[endpoint]) as source:
                assert source.wait_for("tello1", 8.0) is not None
                assert source.unauthenticated == 0 and source.forgeries == 0
            out, _ = proc.communicate(timeout=20)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert proc.returncode == 0, out
    assert creds_file.exists()


def test_a_different_users_file_is_refused_by_the_bridge(creds_file, tmp_path):
    """Another user's credentials file holds another password: a session with it cannot get in."""
    endpoint = f"tcp/{ADDR}:{free_port(ADDR)}"
    other = cr.load_or_create(tmp_path / "other-user" / "zenoh-credentials")
    assert other.password != cr.load_or_create().password
    with SimulatedMotive(lambda: {"tello1": (TELLO, Q)}, address=MOTIVE_ADDR, rate_hz=120) as motive, \
            Bridge(MOTIVE_ADDR, command_port=motive.command_address[1], local_address=ADDR, data_port=0,
                   zenoh_listen=[endpoint]):
        with PoseSource("loopback", connect=[endpoint], credentials=other) as source:
            assert source.wait_for("tello1", 1.5) is None
            assert not source._session.info.peers_zid()
        with PoseSource("loopback", connect=[endpoint]) as source:
            assert source.wait_for("tello1", 5.0) is not None


def test_the_squatters_port_message_reaches_the_command_line(creds_file):
    endpoint = f"tcp/{ADDR}:{free_port(ADDR)}"
    holder = socket.socket()
    holder.bind((ADDR, int(endpoint.rsplit(":", 1)[1])))
    holder.listen()
    try:
        from mocap.bridge import main

        with SimulatedMotive(lambda: {"tello1": (TELLO, Q)}, address=MOTIVE_ADDR, rate_hz=60) as motive:
            rc = main(["--server", MOTIVE_ADDR, "--command-port", str(motive.command_address[1]),
                       "--local-address", ADDR, "--data-port", "0", "--zenoh-listen", endpoint, "--duration", "1"])
        assert rc == 1
    finally:
        holder.close()
