"""Pack/parse round trips (property-based) for bitstreams 3.0, 4.0, 4.1 and 4.2."""

from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocap import natnet as nn

f32 = st.floats(width=32, allow_nan=False)
f64 = st.floats(allow_nan=False)
i32 = st.integers(-(2**31), 2**31 - 1)
u32 = st.integers(0, 2**32 - 1)
u64 = st.integers(0, 2**64 - 1)
i16 = st.integers(-(2**15), 2**15 - 1)
name = st.text(st.characters(blacklist_characters="\0", blacklist_categories=("Cs",)), max_size=12)
xyz = st.tuples(f32, f32, f32)
xyzw = st.tuples(f32, f32, f32, f32)
rigid_body = st.builds(nn.RigidBody, i32, xyz, xyzw, f32, i16)
labeled = st.builds(nn.LabeledMarker, i32, xyz, f32, i16, f32)
analog = st.builds(nn.AnalogDevice, i32, st.lists(st.lists(f32, max_size=4).map(tuple), max_size=3).map(tuple))


def tup(s, n=4):
    return st.lists(s, max_size=n).map(tuple)


@st.composite
def frames(draw, version):
    sized = version >= (4, 1)
    return nn.FrameOfData(
        frame_number=draw(i32),
        marker_sets=draw(tup(st.builds(nn.MarkerSet, name, tup(xyz)), 3)),
        unlabeled_markers=draw(tup(xyz)),
        rigid_bodies=draw(tup(rigid_body, 6)),
        skeletons=draw(tup(st.builds(nn.Skeleton, i32, tup(rigid_body, 3)), 2)),
        assets=draw(tup(st.builds(nn.Asset, i32, tup(rigid_body, 2), tup(labeled, 3)), 2)) if sized else (),
        labeled_markers=draw(tup(labeled, 6)),
        force_plates=draw(tup(analog, 2)),
        devices=draw(tup(analog, 2)),
        timecode=draw(u32), timecode_sub=draw(u32), timestamp=draw(f64),
        stamp_camera_mid_exposure=draw(u64), stamp_data_received=draw(u64), stamp_transmit=draw(u64),
        precision_timestamp_secs=draw(u32) if sized else 0,
        precision_timestamp_frac_secs=draw(u32) if sized else 0,
        params=draw(i16),
    )


VERSIONS = [(3, 0), (3, 1), (4, 0), (4, 1), (4, 2)]


@pytest.mark.parametrize("version", VERSIONS)
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_frame_round_trip(version, data):
    frame = data.draw(frames(version))
    packed = nn.pack_frame(frame, version)
    assert nn.parse(packed, version) == frame
    assert nn.pack_frame(nn.parse_frame(packed, version), version) == packed


def test_frame_layout_sizes():
    """Pin the byte layout: empty frames are header + frame number + counts + suffix."""
    empty = nn.FrameOfData(frame_number=1)
    # 3.0: 8 counts of 4 bytes (no assets), 46-byte suffix
    assert len(nn.pack_frame(empty, (3, 0))) == 4 + 4 + 7 * 4 + 46
    # 4.1: 8 (count, size) pairs (assets added), 54-byte suffix
    assert len(nn.pack_frame(empty, (4, 1))) == 4 + 4 + 8 * 8 + 54
    rb = nn.RigidBody(5, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0), 0.001, 1)
    one = nn.pack_frame(nn.FrameOfData(frame_number=1, rigid_bodies=(rb,)), (4, 1))
    # rigid-body section: count 1, size 38, then id 5
    off = 4 + 4 + 8 + 8
    assert struct.unpack_from("<iii", one, off) == (1, 38, 5)


def test_assets_need_41():
    a = nn.Asset(1, (), ())
    with pytest.raises(ValueError):
        nn.pack_frame(nn.FrameOfData(frame_number=1, assets=(a,)), (4, 0))


def rb_description(version):
    marker = st.builds(nn.RigidBodyMarker, xyz, i32, name if version >= (4, 0) else st.just(""))
    orient = xyzw if version >= (4, 2) else st.just((0.0, 0.0, 0.0, 1.0))
    return st.builds(nn.RigidBodyDescription, name, i32, i32, xyz, tup(marker, 4), orient)


def force_plate_raw(serial: str, channels: list[str]) -> bytes:
    return (struct.pack("<i", 7) + serial.encode() + b"\0" + struct.pack("<5f", 0.4, 0.6, 0, 0, 0)
            + struct.pack("<144f", *range(144)) + struct.pack("<12f", *range(12)) + struct.pack("<ii", 1, 0)
            + struct.pack("<i", len(channels)) + b"".join(c.encode() + b"\0" for c in channels))


def device_raw(dev: str) -> bytes:
    return (struct.pack("<i", 3) + dev.encode() + b"\0" + b"SN-1\0" + struct.pack("<ii", 1, 0)
            + struct.pack("<i", 2) + b"ch1\0ch2\0")


def camera_raw(cam: str) -> bytes:
    return cam.encode() + b"\0" + struct.pack("<7f", 1, 2, 3, 0, 0, 0, 1)


def asset_raw(asset: str, version) -> bytes:
    rb = nn.RigidBodyDescription("bone", 4, -1, (0.0, 0.0, 0.0), (nn.RigidBodyMarker((0.1, 0.0, 0.0), 0, "m1"),))
    body = nn.pack_model_definitions(nn.ModelDefinitions(rigid_bodies=(rb,)), version)
    rb_bytes = body[4 + 4 + 4 + (4 if version >= (4, 1) else 0):]
    marker = b"mk\0" + struct.pack("<i3ffh", 9, 0.0, 1.0, 2.0, 0.01, 0)
    return asset.encode() + b"\0" + struct.pack("<iii", 1, 11, 1) + rb_bytes + struct.pack("<i", 1) + marker


@pytest.mark.parametrize("version", VERSIONS)
@settings(max_examples=100, deadline=None)
@given(data=st.data())
def test_model_definitions_round_trip(version, data):
    """Rigid bodies, marker sets and skeletons kept; force plates, devices, cameras
    (and assets, 4.1+) skipped by their layout, even without the 4.1 size field."""
    rbs = data.draw(tup(rb_description(version), 3))
    sets = data.draw(tup(st.builds(nn.MarkerSetDescription, name, tup(name)), 2))
    skels = data.draw(tup(st.builds(nn.SkeletonDescription, name, i32, tup(rb_description(version), 2)), 2))
    others = [nn.OtherDescription(nn.DD_FORCEPLATE, "FP-1", force_plate_raw("FP-1", ["Fx", "Fy"])),
              nn.OtherDescription(nn.DD_DEVICE, "daq", device_raw("daq")),
              nn.OtherDescription(nn.DD_CAMERA, "cam0", camera_raw("cam0"))]
    if version >= (4, 1):
        others.append(nn.OtherDescription(nn.DD_ASSET, "trained", asset_raw("trained", version)))
    kinds = ([nn.DD_RIGIDBODY] * len(rbs) + [nn.DD_MARKERSET] * len(sets) + [nn.DD_SKELETON] * len(skels)
             + [o.kind for o in others])
    order = tuple(data.draw(st.permutations(kinds)))
    # keep the others in the order they appear
    others_in_order = []
    pool = list(others)
    for k in order:
        if k in (nn.DD_FORCEPLATE, nn.DD_DEVICE, nn.DD_CAMERA, nn.DD_ASSET):
            i = next(i for i, o in enumerate(pool) if o.kind == k)
            others_in_order.append(pool.pop(i))
    defs = nn.ModelDefinitions(rbs, sets, skels, tuple(others_in_order), order)
    packed = nn.pack_model_definitions(defs, version)
    got = nn.parse(packed, version)
    assert got == defs
    assert got.names_by_id() == {rb.id: rb.name for rb in rbs}
    assert nn.pack_model_definitions(got, version) == packed


def test_unknown_description_kind_skipped_by_size_in_41_only():
    rb = nn.RigidBodyDescription("tello1", 1)
    defs = nn.ModelDefinitions(rigid_bodies=(rb,), others=(nn.OtherDescription(42, "", b"\x01\x02\x03"),),
                               order=(42, nn.DD_RIGIDBODY))
    got = nn.parse(nn.pack_model_definitions(defs, (4, 1)), (4, 1))
    assert got.rigid_bodies == (rb,) and got.others[0].kind == 42
    with pytest.raises(nn.NatNetError, match="unknown description kind 42"):
        nn.parse(nn.pack_model_definitions(defs, (3, 0)), (3, 0))


@settings(max_examples=200, deadline=None)
@given(app=name, av=st.tuples(*[st.integers(0, 255)] * 4), nv=st.tuples(st.just(4), st.integers(0, 255), st.integers(0, 255), st.integers(0, 255)),
       freq=u64, port=st.integers(0, 65535), mc=st.booleans(),
       addr=st.tuples(*[st.integers(0, 255)] * 4))
def test_server_info_round_trip(app, av, nv, freq, port, mc, addr):
    if len(app.encode()) > 255:
        return
    info = nn.ServerInfo(app, av, nv, freq, port, mc, ".".join(map(str, addr)))
    assert nn.parse(nn.pack_server_info(info)) == info
    short = nn.ServerInfo(app, av, nv)
    assert nn.parse(nn.pack_server_info(short)) == short


@settings(max_examples=200, deadline=None)
@given(a=u64, b=u64, text=name)
def test_small_messages_round_trip(a, b, text):
    for msg in (nn.EchoRequest(a), nn.EchoResponse(a, b), nn.KeepAlive(), nn.RequestModelDefinitions(),
                nn.RequestFrame(), nn.Disconnect(), nn.Request(text), nn.MessageString(text),
                nn.Response(text.encode()), nn.UnrecognizedRequest(text.encode())):
        assert nn.parse(nn.pack(msg)) == msg
    c = nn.parse(nn.pack_connect("client", (1, 2, 3, 4), (4, 1, 0, 0)))
    assert (c.name, c.application_version, c.natnet_version) == ("client", (1, 2, 3, 4), (4, 1, 0, 0))


def test_unsupported_versions_are_refused():
    with pytest.raises(ValueError):
        nn.parse_frame(nn.pack_frame(nn.FrameOfData(frame_number=1)), (2, 9))
    with pytest.raises(ValueError):
        nn.version_tuple("5.0")
