"""Bad input: truncations and mutations of real and synthetic datagrams raise only
NatNetError, and the error names the byte offset and the field."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocap import bench
from mocap import natnet as nn

VECTORS = Path(__file__).resolve().parents[2] / "shared" / "vectors" / "natnet-3.0-motive-2.1"
REAL = sorted(VECTORS.glob("*.bin")) if VECTORS.is_dir() else []
VERSIONS = [(3, 0), (4, 0), (4, 1), (4, 2)]


def seeds():
    out = [(p.read_bytes(), (3, 0)) for p in REAL]
    out += bench.fuzz_seeds(VECTORS / "raw" / "traffic.pcapng")[-12:]   # the synthetic ones, all versions
    return out


def parse_only_natnet_error(data: bytes, version) -> bool:
    """True if parsed, False if NatNetError; anything else propagates (and fails)."""
    try:
        nn.parse(data, version)
        return True
    except nn.NatNetError as exc:
        assert exc.offset >= 0 and exc.field and str(exc.offset) in str(exc)
        return False


def test_every_truncation_is_rejected():
    for data, v in seeds():
        assert parse_only_natnet_error(data, v)
        for cut in range(len(data)):
            short = data[:cut]
            # as cut: the header's length no longer matches
            assert not parse_only_natnet_error(short, v)
            # with the header fixed up, the body itself is short
            if cut >= 4:
                fixed = short[:2] + struct.pack("<H", cut - 4) + short[4:]
                parse_only_natnet_error(fixed, v)


def test_every_truncated_frame_with_fixed_header_is_rejected():
    """A frame cut anywhere cannot satisfy its exact 46/54-byte suffix."""
    for data, v in seeds():
        if nn.message_id(data) != nn.NAT_FRAMEOFDATA:
            continue
        for cut in range(4, len(data)):
            fixed = data[:2] + struct.pack("<H", cut - 4) + data[4:cut]
            assert not parse_only_natnet_error(fixed, v), (v, cut)


@settings(max_examples=1500, deadline=None)
@given(data=st.data())
def test_random_mutations_raise_only_natnet_error(data):
    pkt, v = data.draw(st.sampled_from(seeds()))
    b = bytearray(pkt)
    for _ in range(data.draw(st.integers(1, 6))):
        i = data.draw(st.integers(0, len(b) - 1))
        b[i] = data.draw(st.integers(0, 255))
    if data.draw(st.booleans()):
        struct.pack_into("<H", b, 2, (len(b) - 4) & 0xFFFF)
    parse_only_natnet_error(bytes(b), data.draw(st.sampled_from(VERSIONS)))


@settings(max_examples=500, deadline=None)
@given(blob=st.binary(max_size=300), mid=st.integers(0, 120), v=st.sampled_from(VERSIONS))
def test_random_bytes_raise_only_natnet_error(blob, mid, v):
    parse_only_natnet_error(struct.pack("<HH", mid, len(blob)) + blob, v)


def test_fuzz_command_core():
    r = bench.fuzz(30_000, seed=1, capture=VECTORS / "raw" / "traffic.pcapng")
    assert r["failures"] == []
    assert r["count"] == 30_000 and r["parsed"] > 0 and r["rejected"] > 0


def _frame(version, **kw):
    rb = nn.RigidBody(2, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0), 0.0, 1)
    return nn.pack_frame(nn.FrameOfData(frame_number=9, rigid_bodies=(rb,), **kw), version)


def test_errors_name_offset_and_field():
    data = bytearray(_frame((3, 0)))
    # 3.0: frame number @4, marker sets @8, unlabeled @12, rigid body count @16
    struct.pack_into("<i", data, 16, 1_000_000)
    with pytest.raises(nn.NatNetError) as e:
        nn.parse_frame(bytes(data), (3, 0))
    assert e.value.offset == 16 and e.value.field == "rigid body count"
    assert "byte offset 16" in str(e.value) and "1000000" in str(e.value)

    struct.pack_into("<i", data, 16, -1)
    with pytest.raises(nn.NatNetError, match="negative count -1"):
        nn.parse_frame(bytes(data), (3, 0))

    data = bytearray(_frame((4, 1)))
    # 4.1: marker sets @8/12, unlabeled @16/20, rigid bodies @24 (count) / @28 (size)
    assert struct.unpack_from("<ii", data, 24) == (1, 38)
    struct.pack_into("<i", data, 28, 40)
    with pytest.raises(nn.NatNetError) as e:
        nn.parse_frame(bytes(data), (4, 1))
    assert e.value.field == "rigid body size"

    data = bytearray(_frame((3, 0)))
    struct.pack_into("<i", data, len(data) - 4, 7)
    with pytest.raises(nn.NatNetError, match="end-of-data tag"):
        nn.parse_frame(bytes(data), (3, 0))

    with pytest.raises(nn.NatNetError, match="payload length"):
        nn.parse(_frame((3, 0)) + b"\0")
    with pytest.raises(nn.NatNetError, match="header"):
        nn.parse(b"\x07\x00")
    with pytest.raises(nn.NatNetError, match="unknown message id 77"):
        nn.parse(b"\x4d\x00\x00\x00")
    with pytest.raises(nn.NatNetError):        # a 3.0 frame read as 4.1
        nn.parse_frame(_frame((3, 0)), (4, 1))


def test_model_definition_errors():
    defs = nn.ModelDefinitions(rigid_bodies=(nn.RigidBodyDescription("tello1", 1),))
    data = bytearray(nn.pack_model_definitions(defs, (3, 0)))
    # count @4, type @8, name "tello1\0" @12..18, id @19, parent @23, offset @27, marker count @39
    struct.pack_into("<i", data, 39, 50_000_000)
    with pytest.raises(nn.NatNetError) as e:
        nn.parse(bytes(data), (3, 0))
    assert e.value.offset == 39 and "marker count" in e.value.field
    payload = struct.pack("<ii", 1, nn.DD_MARKERSET) + b"all"        # name without its NUL
    with pytest.raises(nn.NatNetError, match="NUL") as e:
        nn.parse(struct.pack("<HH", nn.NAT_MODELDEF, len(payload)) + payload, (3, 0))
    assert e.value.offset == 12 and "marker set name" in e.value.field
