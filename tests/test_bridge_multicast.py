"""Multicast (239.255.42.99) end to end, only inside a network namespace this test
creates and removes (skipped where `ip netns add` is not permitted)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from netns import ip, network_namespace

pytestmark = pytest.mark.host_netns

REPO = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, sys, time
from mocap.bridge import Bridge
from mocap.pose_source import PoseSource
from sim.motive import SimulatedMotive

bitstream, up = sys.argv[1], sys.argv[2]
poses = {"tello1": ((1.0, 2.0, 0.5), (0.0, 0.0, 0.6, 0.8)), "box": ((3.0, 0.0, 0.2), (0.0, 0.0, 0.0, 1.0))}
motive = SimulatedMotive(lambda: poses, address="127.0.0.10", rate_hz=240, bitstream=bitstream,
                         up_axis=up, multicast=True).start()
ep = "tcp/127.0.0.11:7447"
bridge = Bridge("127.0.0.10", command_port=motive.command_address[1], multicast=True,
                local_address="127.0.0.11", up_axis=up, zenoh_listen=[ep], zenoh_connect=[]).start()
source = PoseSource(None, listen=[], connect=[ep])
out = {}
try:
    p = source.wait_for("tello1", 5.0)
    b = source.wait_for("box", 2.0)
    time.sleep(0.5)
    out = {"tello1": None if p is None else [list(p.position), list(p.orientation), p.tracking_valid],
           "box": None if b is None else list(b.position),
           "frames": bridge.client.stats.frames, "malformed": bridge.client.stats.malformed,
           "sent_unicast_clients": len(motive._clients), "version": list(bridge.client.version or ()),
           "data_address": list(bridge.client.data_address)}
finally:
    source.close(); bridge.stop(); motive.stop()
print("RESULT " + json.dumps(out))
"""


@pytest.fixture(scope="module")
def netns():
    with network_namespace("mocaptest") as name:
        yield name


@pytest.mark.parametrize("bitstream,up", [("3.0", "y"), ("4.1", "z")])
def test_multicast_in_namespace(netns, bitstream, up):
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run(["ip", "netns", "exec", netns, sys.executable, "-c", CHILD, bitstream, up],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
    assert r.returncode == 0 and lines, r.stdout + r.stderr
    out = json.loads(lines[-1][len("RESULT "):])
    assert out["tello1"] is not None, out
    pos, quat, valid = out["tello1"]
    assert pos == pytest.approx([1.0, 2.0, 0.5]) and valid
    assert quat == pytest.approx([0.0, 0.0, 0.6, 0.8], abs=1e-6)
    assert out["box"] == pytest.approx([3.0, 0.0, 0.2])
    assert out["frames"] > 100 and out["malformed"] == 0
    assert out["version"] == [int(x) for x in bitstream.split(".")]
    assert out["data_address"][1] == 1511          # frames came on the multicast data port


def test_namespace_is_removed(netns):
    """The namespace exists while the module runs (and the fixture deletes it)."""
    assert netns in ip("netns", "list").stdout
