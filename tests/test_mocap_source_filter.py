"""The bridge reads NatNet only from the server it connected to, and one datagram cannot flood Zenoh.

What an adversarial probe did to the bridge before: one unsolicited NAT_MODELDEF from another address swapped
the names `tello1` and `box` for good; frames from any address were published; one 64 KB datagram became
1,700 Zenoh puts. Simulated Motive on 127.0.0.10, the bridge on 127.0.0.11, the intruder on 127.0.0.12.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mocap import natnet as nn
from mocap import wire
from mocap.bridge import Bridge
from mocap.pose_source import PoseSource
from sim.motive import SimulatedMotive
from netns import network_namespace
from test_mocap_helpers import wait_until, zenoh_endpoint

MOTIVE_ADDR = "127.0.0.10"
BRIDGE_ADDR = "127.0.0.11"
INTRUDER_ADDR = "127.0.0.12"
REPO = Path(__file__).resolve().parents[1]
Q = (0.0, 0.0, 0.0, 1.0)
TELLO = (1.0, 0.5, 1.0)
BOX = (3.0, 1.5, 0.35)


@pytest.fixture(autouse=True)
def credentials(tmp_path, monkeypatch):
    monkeypatch.setenv("TELLO_NPE_ZENOH_CREDENTIALS", str(tmp_path / "creds" / "zenoh-credentials"))


class Rig:
    def __init__(self, rate_hz=240.0):
        self.motive = SimulatedMotive(lambda: {"tello1": (TELLO, Q), "box": (BOX, Q)}, address=MOTIVE_ADDR,
                                      rate_hz=rate_hz)
        self.endpoint = zenoh_endpoint(BRIDGE_ADDR)

    def __enter__(self):
        self.motive.start()
        self.bridge = Bridge(MOTIVE_ADDR, command_port=self.motive.command_address[1], local_address=BRIDGE_ADDR,
                             data_port=0, zenoh_listen=[self.endpoint], echo_interval=0.2,
                             status_interval=0.25).start()
        self.source = PoseSource(None, connect=[self.endpoint])
        self.seen = []             # every pose that reaches the flight's session, checked or not
        self._watch = self.source._session.declare_subscriber(
            wire.ALL_POSES, lambda s: self.seen.append(wire.decode_pose(s.payload.to_bytes())))
        assert self.source.wait_for("tello1", 5.0) and self.source.wait_for("box", 2.0)
        return self

    def __exit__(self, *exc):
        self._watch.undeclare()
        self.source.close()
        self.bridge.stop()
        self.motive.stop()

    def intruder(self, address=INTRUDER_ADDR):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((address, 0))
        return s


def swapped_models(ids):
    """Model definitions with the names of tello1 and box swapped."""
    rbs = (nn.RigidBodyDescription("box", ids["tello1"], -1, (0.0, 0.0, 0.0), ()),
           nn.RigidBodyDescription("tello1", ids["box"], -1, (0.0, 0.0, 0.0), ()))
    return nn.pack_model_definitions(nn.ModelDefinitions(rigid_bodies=rbs), (3, 0))


def forged_frame(number, rid, pos, count=1):
    bodies = tuple(nn.RigidBody(rid if isinstance(rid, int) else rid[i % len(rid)], pos, Q, 0.0, 1)
                   for i in range(count))
    return nn.pack_frame(nn.FrameOfData(frame_number=number, rigid_bodies=bodies), (3, 0))


def test_unsolicited_model_definitions_do_not_rename_bodies():
    with Rig() as rig:
        client = rig.bridge.client
        names = dict(client.names)
        ids = {v: k for k, v in names.items()}
        bad = rig.intruder()
        for target in (client.command_address, client.data_address):
            bad.sendto(swapped_models(ids), target)
        bad.close()
        # ...and from Motive's own command socket, with no request outstanding
        rig.motive._cmd.sendto(swapped_models(ids), client.command_address)
        time.sleep(0.5)
        assert client.names == names
        assert wait_until(lambda: client.stats.foreign >= 2 and client.stats.unsolicited >= 1, 2.0)
        assert client.stats.last_foreign.startswith(INTRUDER_ADDR + ":")
        n = len(rig.seen)
        time.sleep(0.2)
        assert all(p.position == pytest.approx(TELLO) for p in rig.seen[n:] if p.id == ids["tello1"])
        assert rig.source.latest("tello1").position == pytest.approx(TELLO)
        assert rig.source.latest("box").position == pytest.approx(BOX)
        assert wait_until(lambda: (rig.source.status or {}).get("foreign_datagrams", 0) >= 2, 2.0)
        assert rig.source.status["unsolicited_models"] >= 1


def test_frames_from_another_address_are_not_published():
    with Rig() as rig:
        client = rig.bridge.client
        rid = {v: k for k, v in client.names.items()}["tello1"]
        bad = rig.intruder()
        for i in range(50):
            data = forged_frame((client.last_frame_number or 0) + 1 + i, rid, (9.0, 9.0, 9.0))
            bad.sendto(data, client.command_address)
            bad.sendto(data, client.data_address)
        bad.close()
        time.sleep(0.5)
        assert not any(p.position[0] > 8 for p in rig.seen)
        assert wait_until(lambda: client.stats.foreign >= 100, 2.0)
        assert rig.source.forgeries == 0


def test_one_big_datagram_is_not_a_flood():
    """A 64 KB frame listing 1,700 rigid bodies: from another address it is skipped unread; from the server's
    address (a spoofer) it is one put per named body, and the rest are counted."""
    with Rig(rate_hz=60.0) as rig:
        client, bridge = rig.bridge.client, rig.bridge
        rid = {v: k for k, v in client.names.items()}["tello1"]
        data = forged_frame((client.last_frame_number or 0) + 10_000, rid, (9.0, 9.0, 9.0), count=1700)
        assert len(data) > 64_000
        bad = rig.intruder()
        bad.sendto(data, client.command_address)
        bad.close()
        time.sleep(0.3)
        assert not any(p.position[0] > 8 for p in rig.seen)
        assert wait_until(lambda: client.stats.foreign >= 1, 2.0)
        spoof = rig.intruder(MOTIVE_ADDR)            # the server's address, another port
        published = bridge.published
        spoof.sendto(data, client.command_address)
        spoof.close()
        time.sleep(0.5)
        assert sum(1 for p in rig.seen if p.position[0] > 8) == 1
        assert wait_until(lambda: bridge.duplicate_bodies + bridge.bodies_over_cap >= 1699, 2.0)
        assert bridge.bodies_over_cap == 1700 - bridge.max_bodies_per_frame
        assert bridge.duplicate_bodies == bridge.max_bodies_per_frame - 1
        assert bridge.published - published < 1 + 2 * 60          # the spoof's one put + ~1 s of real frames
        # the flight refuses it anyway: far ahead of the clock, and a jump
        assert wait_until(lambda: rig.source.forgeries >= 1, 1.0)
        assert rig.source.latest("tello1").position == pytest.approx(TELLO)


def test_publish_cap_counts_distinct_bodies():
    """Unit level: 1,700 distinct named bodies in one frame make max_bodies_per_frame puts."""
    from mocap.zenoh_config import open_session

    session = open_session(None, listen=[], connect=[])
    try:
        bridge = Bridge(MOTIVE_ADDR, session=session, max_bodies_per_frame=64)
        bridge.client.names = {i: f"body{i}" for i in range(1, 1701)}
        got = []
        sub = session.declare_subscriber(wire.ALL_POSES, lambda s: got.append(str(s.key_expr)))
        frame = nn.parse_frame(forged_frame(7, list(range(1, 1701)), (1.0, 1.0, 1.0), count=1700), (3, 0))
        bridge._on_frame(frame, time.monotonic_ns())
        assert wait_until(lambda: len(got) >= 64, 2.0)
        time.sleep(0.2)
        assert len(got) == 64 and bridge.published == 64 and bridge.bodies_over_cap == 1636
        sub.undeclare()
        for pub in bridge._publishers.values():
            pub.undeclare()
    finally:
        session.close()


def test_late_frames_are_not_published():
    """A frame numbered below the last one (from the server's address) is not handed on: the bridge's stream per
    body only advances, which is what lets the flight tell a second stream apart."""
    with Rig() as rig:
        client = rig.bridge.client
        rid = {v: k for k, v in client.names.items()}["tello1"]
        spoof = rig.intruder(MOTIVE_ADDR)
        before = client.stats.out_of_order
        for _ in range(20):
            spoof.sendto(forged_frame(client.last_frame_number - 3, rid, (7.0, 7.0, 7.0)), client.command_address)
            time.sleep(0.005)
        spoof.close()
        assert wait_until(lambda: client.stats.out_of_order >= before + 20, 2.0)
        time.sleep(0.1)
        assert not any(p.position[0] > 6 for p in rig.seen)


# --- multicast: a second Motive on the same group -------------------------------------------------------------

CHILD = r"""
import json, sys, time
from mocap.bridge import Bridge
from mocap.pose_source import PoseSource
from sim.motive import SimulatedMotive

real = {"tello1": ((1.0, 2.0, 0.5), (0.0, 0.0, 0.0, 1.0)), "box": ((3.0, 0.0, 0.2), (0.0, 0.0, 0.0, 1.0))}
rogue = {"box": ((9.0, 9.0, 9.0), (0.0, 0.0, 0.0, 1.0)), "tello1": ((8.0, 8.0, 8.0), (0.0, 0.0, 0.0, 1.0))}
motive = SimulatedMotive(lambda: real, address="127.0.0.10", rate_hz=240, multicast=True).start()
other = SimulatedMotive(lambda: rogue, address="127.0.0.12", rate_hz=240, multicast=True).start()
other.frame_number = 10**6
ep = "tcp/127.0.0.11:7447"
bridge = Bridge("127.0.0.10", command_port=motive.command_address[1], multicast=True,
                local_address="127.0.0.11", zenoh_listen=[ep], zenoh_connect=[]).start()
source = PoseSource(None, connect=[ep])
seen = []
watch = source._session.declare_subscriber("mocap/rigid_bodies/*/pose", lambda s: seen.append(s.payload.to_bytes()))
out = {}
try:
    p = source.wait_for("tello1", 5.0)
    time.sleep(1.0)
    from mocap import wire
    out = {"tello1": None if p is None else list(source.latest("tello1").position),
           "box": list(source.latest("box").position),
           "max_x_seen": max(wire.decode_pose(b).position[0] for b in seen),
           "foreign": bridge.client.stats.foreign, "forgeries": source.forgeries,
           "names": sorted(bridge.client.names.values())}
finally:
    watch.undeclare(); source.close(); bridge.stop(); motive.stop(); other.stop()
print("RESULT " + json.dumps(out))
"""


@pytest.fixture
def netns():
    with network_namespace("mocapfilter") as name:
        yield name


@pytest.mark.host_netns
def test_multicast_takes_only_the_servers_stream(netns):
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run(["ip", "netns", "exec", netns, sys.executable, "-c", CHILD], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=60)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
    assert r.returncode == 0 and lines, r.stdout + r.stderr
    out = json.loads(lines[-1][len("RESULT "):])
    assert out["tello1"] == pytest.approx([1.0, 2.0, 0.5]) and out["box"] == pytest.approx([3.0, 0.0, 0.2])
    assert out["max_x_seen"] < 5 and out["foreign"] > 100 and out["forgeries"] == 0
    assert out["names"] == ["box", "tello1"]
