"""The real Motive 2.1 capture decoded exactly as OptiTrack's own SampleClient did.

Vectors are read in place from ../shared/vectors (never copied).
"""

from __future__ import annotations

import math
import os
import re
from decimal import ROUND_HALF_UP, Decimal
from pathlib import Path

import numpy as np
import pytest

from mocap import natnet as nn
from mocap.frames import to_world, yup_to_world
from mocap.pcapng import udp_datagrams

VECTORS = Path(__file__).resolve().parents[2] / "shared" / "vectors" / "natnet-3.0-motive-2.1"
# Outside CI a checkout without ../shared skips these; in CI the vectors must be there.
if os.environ.get("CI") and not VECTORS.is_dir():
    raise RuntimeError(f"CI: the real NatNet captures are missing at {VECTORS}")
pytestmark = pytest.mark.skipif(not VECTORS.is_dir(), reason=f"no vectors at {VECTORS}")


DIGITS = 17


def f2(v: float) -> str:
    """What the oracle's %.2f printed. Its (Windows) C runtime first takes the
    value to DIGITS significant digits, then rounds half away from zero:
    1356.125 prints as 1356.13 and 1356.17499999999995 as 1356.18, while
    1356.2249999999999 stays 1356.22 (15 or 16 digits would print 1356.23)."""
    return str(Decimal(f"{v:.{DIGITS}g}").quantize(Decimal("0.01"), rounding=ROUND_HALF_UP))


# --- the oracle (SampleClient_output.txt) --------------------------------------

_NUM = r"(-?\d+\.\d+)"
_RB_HEAD = re.compile(r"^Rigid Body \[ID=(\d+)\s+Error=" + _NUM + r"\s+Valid=(\d)\]")
_RB_POSE = re.compile(r"^\t" + r"\t".join([_NUM] * 7) + r"\s*$")
_OTHER = re.compile(r"^Other Marker (\d+) : " + _NUM + r"\t" + _NUM + r"\t" + _NUM)
_LABELED = re.compile(
    r"^Labeled Marker \[ModelID=(\d+), MarkerID=(\d+), Occluded=(\d), PCSolved=(\d), ModelSolved=(\d)\] "
    r"\[size=" + _NUM + r"\] \[pos=" + _NUM + "," + _NUM + "," + _NUM + r"\]")
_COUNT = re.compile(r"^(Other Markers|Rigid Bodies|Skeletons|Labeled Markers|Force Plate|Device) \[Count=(\d+)\]")


def oracle_frames() -> dict[int, dict]:
    """Frame id -> what SampleClient printed for it. Its threads interleave other
    lines (model definitions, status) into the frame blocks; those are ignored."""
    frames: dict[int, dict] = {}
    cur = None
    for line in (VECTORS / "raw" / "SampleClient_output.txt").read_text().splitlines():
        if line.startswith("FrameID : "):
            fid = int(line.split(":")[1])
            assert fid not in frames, f"frame {fid} printed twice"
            cur = frames[fid] = {"others": [], "rbs": [], "labeled": [], "counts": {}}
            continue
        if cur is None:
            continue
        if line.startswith("Timestamp : "):
            cur["timestamp"] = line.split(":")[1].strip()
        elif line.startswith("Software latency : "):
            cur["software_latency"] = line.split(":")[1].split()[0]
        elif line.startswith("System latency : "):
            cur["system_latency"] = line.split(":")[1].split()[0]
        elif m := _COUNT.match(line):
            cur["counts"][m.group(1)] = int(m.group(2))
        elif m := _OTHER.match(line):
            cur["others"].append(m.groups()[1:])
        elif m := _RB_HEAD.match(line):
            cur["rbs"].append({"id": int(m.group(1)), "error": m.group(2), "valid": int(m.group(3))})
        elif m := _RB_POSE.match(line):
            cur["rbs"][-1]["pose"] = m.groups()
        elif m := _LABELED.match(line):
            cur["labeled"].append(m.groups())
    return frames


@pytest.fixture(scope="module")
def capture():
    return udp_datagrams(VECTORS / "raw" / "traffic.pcapng")


@pytest.fixture(scope="module")
def server_info(capture):
    infos = [nn.parse(d.payload) for d in capture if nn.message_id(d.payload) == nn.NAT_SERVERINFO]
    assert infos
    return infos[0]


@pytest.fixture(scope="module")
def decoded(capture, server_info):
    version = server_info.bitstream
    return [nn.parse_frame(d.payload, version) for d in capture
            if nn.message_id(d.payload) == nn.NAT_FRAMEOFDATA]


def test_capture_has_the_session(capture):
    kinds = [nn.message_id(d.payload) for d in capture]
    assert kinds.count(nn.NAT_FRAMEOFDATA) == 518
    for mid in (nn.NAT_DISCOVERY, nn.NAT_CONNECT, nn.NAT_SERVERINFO, nn.NAT_REQUEST_MODELDEF,
                nn.NAT_MODELDEF, nn.NAT_ECHOREQUEST, nn.NAT_ECHORESPONSE):
        assert mid in kinds


def test_every_datagram_decodes_and_frames_repack_exactly(capture, server_info):
    version = server_info.bitstream
    for d in capture:
        msg = nn.parse(d.payload, version)
        # server info's 256-byte name field and the string requests carry stale
        # bytes after their NUL; everything else re-packs byte for byte
        if isinstance(msg, (nn.FrameOfData, nn.ModelDefinitions, nn.EchoRequest, nn.EchoResponse,
                            nn.Connect, nn.Response, nn.UnrecognizedRequest, nn.RequestModelDefinitions)):
            assert nn.pack(msg, version) == d.payload


def test_frames_are_consecutive(decoded):
    ids = [f.frame_number for f in decoded]
    assert ids == list(range(162734, 163252))


def test_frames_match_sample_client(decoded, server_info):
    oracle = oracle_frames()
    assert len(oracle) == 251
    by_id = {f.frame_number: f for f in decoded}
    missing = sorted(set(oracle) - set(by_id))
    assert not missing, f"oracle frames not in the capture: {missing[:5]}"
    freq = server_info.clock_frequency
    for fid, want in oracle.items():
        got = by_id[fid]
        assert want["timestamp"] == f2(got.timestamp), fid
        assert want["system_latency"] == f2((got.stamp_transmit - got.stamp_camera_mid_exposure) * 1000.0 / freq)
        assert want["software_latency"] == f2((got.stamp_transmit - got.stamp_data_received) * 1000.0 / freq)
        c = want["counts"]
        assert c["Other Markers"] == len(got.unlabeled_markers) == len(want["others"])
        assert c["Rigid Bodies"] == len(got.rigid_bodies) == len(want["rbs"])
        assert c["Skeletons"] == len(got.skeletons)
        assert c["Labeled Markers"] == len(got.labeled_markers) == len(want["labeled"])
        assert c["Force Plate"] == len(got.force_plates) and c["Device"] == len(got.devices)
        for (wx, wy, wz), p in zip(want["others"], got.unlabeled_markers):
            assert (wx, wy, wz) == tuple(f2(v) for v in p), fid
        for w, rb in zip(want["rbs"], got.rigid_bodies):
            assert w["id"] == rb.id
            assert w["error"] == f2(rb.error)
            assert w["valid"] == int(rb.tracking_valid)
            assert w["pose"] == tuple(f2(v) for v in (*rb.position, *rb.orientation)), fid
        for w, m in zip(want["labeled"], got.labeled_markers):
            model, marker, occl, pcs, ms, size, x, y, z = w
            assert (int(model), int(marker)) == (m.model_id, m.marker_id)
            assert (int(occl), int(pcs), int(ms)) == (m.occluded, m.point_cloud_solved, m.model_solved)
            assert size == f2(m.size)
            assert (x, y, z) == tuple(f2(v) for v in m.position)


def test_server_info_packet():
    info = nn.parse((VECTORS / "serverinfo_packet_v3.bin").read_bytes())
    assert isinstance(info, nn.ServerInfo)
    assert info.application == "Motive"
    assert info.application_version == (2, 1, 0, 0)
    assert info.natnet_version == (3, 0, 0, 0) and info.bitstream == (3, 0)
    assert info.clock_frequency == 3312787
    assert info.data_port == 1511
    assert info.multicast is True and info.multicast_address == "239.255.42.99"
    again = nn.parse_server_info(nn.pack_server_info(info))
    assert again == info


def _oracle_model_text() -> str:
    text = (VECTORS / "raw" / "SampleClient_output.txt").read_text()
    start = text.index("Received 3 Data Descriptions")
    return text[start:text.index("FrameID", start)]


def test_model_definitions_packet_matches_sample_client():
    defs = nn.parse((VECTORS / "modeldef_packet_v3.bin").read_bytes(), (3, 0))
    assert isinstance(defs, nn.ModelDefinitions)
    assert defs.order == (nn.DD_RIGIDBODY, nn.DD_MARKERSET, nn.DD_MARKERSET)
    text = _oracle_model_text()
    (rb,) = defs.rigid_bodies
    assert f"RigidBody Name : {rb.name}" in text and rb.name == "RaceQuad"
    assert f"RigidBody ID : {rb.id}" in text and rb.id == 2
    assert f"RigidBody Parent ID : {rb.parent_id}" in text and rb.parent_id == -1
    assert "Parent Offset : " + ",".join(f2(v) for v in rb.offset) in text
    positions = re.findall(r"Position: " + _NUM + ", " + _NUM + ", " + _NUM, text)
    assert positions == [tuple(f2(v) for v in m.offset) for m in rb.markers]
    assert [(s.name, s.marker_names) for s in defs.marker_sets] == [
        ("RaceQuad", tuple(f"Marker{i}" for i in range(1, 6))),
        ("all", tuple(f"RaceQuad_{i}" for i in range(1, 6))),
    ]
    assert defs.names_by_id() == {2: "RaceQuad"}


def test_model_definitions_in_capture_are_the_packet(capture):
    pkt = (VECTORS / "modeldef_packet_v3.bin").read_bytes()
    assert pkt in [d.payload for d in capture]


def test_single_packet_files():
    frame = nn.parse((VECTORS / "mocapframe_packet_v3.bin").read_bytes(), (3, 0))
    assert frame.frame_number == 162734 and len(frame.rigid_bodies) == 1
    occl = nn.parse((VECTORS / "mocapframe_packet_occluded_v3.bin").read_bytes(), (3, 0))
    assert [s.name for s in occl.marker_sets] == ["FakeTree", "all"]
    assert any(m.occluded for m in occl.labeled_markers)
    req = nn.parse((VECTORS / "echorequest_packet_v3.bin").read_bytes())
    resp = nn.parse((VECTORS / "echoresponse_packet_v3.bin").read_bytes())
    assert isinstance(req, nn.EchoRequest) and isinstance(resp, nn.EchoResponse)
    assert resp.client_stamp == req.client_stamp
    conn = nn.parse((VECTORS / "connect_packet_v3.bin").read_bytes())
    assert isinstance(conn, nn.Connect) and conn.name == "NatNetLib" and conn.natnet_version == (3, 0, 0, 0)
    disc = nn.parse((VECTORS / "discovery_packet_v3.bin").read_bytes())
    assert isinstance(disc, nn.Discovery)
    assert nn.parse((VECTORS / "requestmodeldef_packet_v3.bin").read_bytes()) == nn.RequestModelDefinitions()
    assert nn.pack_connect() == (VECTORS / "connect_packet_v3.bin").read_bytes()
    assert nn.pack_discovery() == (VECTORS / "discovery_packet_v3.bin").read_bytes()
    assert nn.pack_request_model_definitions() == (VECTORS / "requestmodeldef_packet_v3.bin").read_bytes()
    assert nn.pack_echo_request(req.client_stamp) == (VECTORS / "echorequest_packet_v3.bin").read_bytes()


# --- y-up -> z-up on the real frames ---------------------------------------------


def _rot(q) -> np.ndarray:
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


R_YUP_TO_ZUP = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])


def test_yup_to_zup_on_real_frames(decoded):
    """The body's markers, placed by its pose and the model definition's marker
    offsets, land on the labeled markers Motive measured: in Motive's y-up frame,
    and again after both are converted to the world's z-up frame."""
    defs = nn.parse((VECTORS / "modeldef_packet_v3.bin").read_bytes(), (3, 0))
    # Motive 2.1 lists the model's marker offsets with x mirrored against the
    # streamed pose: with x negated they fit the measured markers to ~1 mm, and
    # no proper rotation fits them as sent (the best fit has det -1).
    offsets = np.array([m.offset for m in defs.rigid_bodies[0].markers]) * np.array([-1.0, 1.0, 1.0])
    assert np.linalg.det(R_YUP_TO_ZUP) == pytest.approx(1.0)
    for frame in decoded:
        rb = frame.rigid_bodies[0]
        measured = {m.marker_id: np.array(m.position) for m in frame.labeled_markers if m.model_id == rb.id}
        p, q = np.array(rb.position), rb.orientation
        placed = p + offsets @ _rot(q).T
        for i in range(len(offsets)):
            if i + 1 in measured:
                assert np.linalg.norm(placed[i] - measured[i + 1]) < 0.01
        pw, qw = yup_to_world(rb.position, rb.orientation)
        assert pw[2] == pytest.approx(rb.position[1])          # height is Motive's y
        assert pw[2] > 1.3                                      # ~1.45 m up in the oracle
        assert math.isclose(sum(v * v for v in qw), 1.0, rel_tol=1e-5)
        # orientation re-expressed on both sides: R_w = R R_m R^T
        np.testing.assert_allclose(_rot(qw), R_YUP_TO_ZUP @ _rot(q) @ R_YUP_TO_ZUP.T, atol=1e-6)
        placed_w = np.array(pw) + (offsets @ R_YUP_TO_ZUP.T) @ _rot(qw).T
        for i in range(len(offsets)):
            if i + 1 in measured:
                assert np.linalg.norm(placed_w[i] - R_YUP_TO_ZUP @ measured[i + 1]) < 0.01
        assert to_world(rb.position, rb.orientation, "z") == (rb.position, rb.orientation)
