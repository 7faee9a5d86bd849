"""The mock Tello's pure parts: command parsing and SDK ranges, state text, read replies,
H.264 access units and packetising, frame stamps, fault profiles. No sockets."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sim.faults import BUILTIN, FaultProfileError, TelloFaultInjector, TelloFaults, load_profile, parse_profile
from sim.mock_tello import (ERR_NOT_FLYING, ERR_PARAM, ERR_RANGE, Telemetry, format_state, parse_command, parse_rc,
                            read_reply, serial_for, telemetry, validate)
from sim.twin import DroneState
from sim.video import AUD, NAL_AUD, NAL_IDR, NAL_PPS, NAL_SPS, H264Encoder, embed_stamp, nal_type, packetise, \
    read_stamp, split_nals

SDK_STATE_KEYS = ["mid", "x", "y", "z", "mpry", "pitch", "roll", "yaw", "vgx", "vgy", "vgz", "templ", "temph",
                  "tof", "h", "bat", "baro", "time", "agx", "agy", "agz"]


def drone_state(**kw) -> DroneState:
    base = dict(position=np.zeros(3), velocity_world=np.zeros(3), yaw=0.0, yaw_rate=0.0, roll=0.0, pitch=0.0,
                acceleration_world=np.zeros(3), phase="landed", battery=87.4, flight_time=0.0, crashed=False,
                crash_reason=None)
    base.update(kw)
    return DroneState(**base)


# ------------------------------------------------------------------ commands


def test_parse_command_splits_words_and_rejects_garbage():
    c = parse_command(b"forward 50\r\n")
    assert (c.word, c.args, c.text) == ("forward", ("50",), "forward 50")
    assert parse_command(b"   ") is None
    assert parse_command(b"\xff\xfe") is None


@pytest.mark.parametrize("text,flying,expected", [
    ("forward 20", True, None), ("back 500", True, None), ("up 19", True, ERR_RANGE), ("left 501", True, ERR_RANGE),
    ("right x", True, ERR_PARAM), ("down", True, ERR_PARAM), ("forward 50", False, ERR_NOT_FLYING),
    ("cw 1", True, None), ("ccw 360", True, None), ("cw 0", True, ERR_RANGE), ("ccw 361", True, ERR_RANGE),
    ("go 100 0 0 50", True, None), ("go 10 -20 20 50", True, ERR_RANGE), ("go 501 0 0 50", True, ERR_RANGE),
    ("go 100 0 0 9", True, ERR_RANGE), ("go 100 0 0 50", False, ERR_NOT_FLYING),
    ("speed 10", False, None), ("speed 101", False, ERR_RANGE), ("port 8890 11111", False, None),
    ("port 80 11111", False, ERR_RANGE), ("setfps high", False, None), ("setfps fast", False, ERR_PARAM),
    ("setresolution low", False, None), ("setbitrate 5", False, None), ("setbitrate 6", False, ERR_RANGE),
    ("wifi ssid pass", False, None), ("ap ssid", False, ERR_PARAM),
])
def test_validate_applies_the_sdk_ranges(text, flying, expected):
    assert validate(parse_command(text), flying) == expected


def test_rc_needs_four_integers_in_range():
    assert parse_rc(parse_command("rc -100 0 50 100")) == (-100, 0, 50, 100)
    assert parse_rc(parse_command("rc 0 0 0")) is None
    assert parse_rc(parse_command("rc 0 0 0 101")) is None
    assert parse_rc(parse_command("rc a 0 0 0")) is None


# ------------------------------------------------------------------ state and reads


def test_state_text_has_every_sdk_key_in_order_and_djitellopy_parses_it():
    from djitellopy import Tello  # importing binds nothing; parse_state is pure

    t = telemetry(drone_state(), yaw0=0.0)
    text = format_state(t)
    assert text.endswith(";\r\n")
    keys = [f.split(":")[0] for f in text.strip().split(";") if f]
    assert keys == SDK_STATE_KEYS
    parsed = Tello.parse_state(text)
    assert parsed["bat"] == 87 and parsed["h"] == 0 and parsed["tof"] == 10
    assert parsed["agz"] == pytest.approx(-1000.0, abs=0.5)  # standing: 1 g of specific force, z down
    assert parsed["mid"] == -2  # mission pads off


def test_telemetry_frames_and_units():
    # flying 1.2 m up, heading 90 deg CCW of the power-on heading, moving along world +y (its forward) at 0.5 m/s,
    # climbing at 0.3 m/s
    st = drone_state(position=np.array([1.0, 2.0, 1.2]), velocity_world=np.array([0.0, 0.5, 0.3]),
                     yaw=math.pi / 2, phase="flying", flight_time=12.7)
    t = telemetry(st, yaw0=0.0)
    assert t.yaw == -90  # Tello yaw is clockwise positive
    assert (t.vgx, t.vgy, t.vgz) == (0, -5, -3)  # power-on frame: +y world is to the left -> vgy negative; up -> vgz < 0
    assert t.h == 120 and t.tof == 120 and t.time == 12
    assert t.baro == pytest.approx(101.2)
    # falling freely: specific force is zero
    fall = telemetry(drone_state(acceleration_world=np.array([0.0, 0.0, -9.81]), phase="falling"), 0.0)
    assert fall.agz == pytest.approx(0.0, abs=1e-6)


def test_read_replies_use_the_drones_formats():
    t = Telemetry(pitch=1, roll=-2, yaw=30, h=98, tof=104, bat=55, time=7, templ=61, temph=63, baro=101.25)
    assert read_reply("battery?", t, 100, "SN") == "55"
    assert read_reply("speed?", t, 100, "SN") == "100.0"
    assert read_reply("time?", t, 100, "SN") == "7s"
    assert read_reply("height?", t, 100, "SN") == "10dm"
    assert read_reply("temp?", t, 100, "SN") == "61~63C"
    assert read_reply("attitude?", t, 100, "SN") == "pitch:1;roll:-2;yaw:30;"
    assert float(read_reply("baro?", t, 100, "SN")) == pytest.approx(101.25)
    assert read_reply("tof?", t, 100, "SN") == "1040mm"
    assert read_reply("sdk?", t, 100, "SN") == "20"
    assert read_reply("sn?", t, 100, "SN") == "SN"
    with pytest.raises(ValueError):
        read_reply("land", t, 100, "SN")


def test_serials_differ_per_address_and_have_the_tellos_length():
    a, b = serial_for("127.0.0.2", 9889), serial_for("127.0.0.3", 9889)
    assert a != b and len(a) == len(b) == 14


# ------------------------------------------------------------------ video


def _scene(i: int) -> np.ndarray:
    yy, xx = np.mgrid[0:240, 0:320]
    img = np.stack([(xx + 4 * i) % 256, yy, np.full_like(xx, 128)], axis=-1).astype(np.uint8)
    return np.repeat(np.repeat(img, 2, axis=0), 2, axis=1)  # 640x480


def test_split_nals_and_types():
    stream = b"\x00\x00\x00\x01\x67abc" + b"\x00\x00\x01\x68de" + AUD
    nals = split_nals(stream)
    assert b"".join(nals) == stream
    assert [nal_type(n) for n in nals] == [NAL_SPS, NAL_PPS, NAL_AUD]
    with pytest.raises(ValueError):
        nal_type(b"\x01\x02")


def test_packetise_keeps_every_byte_in_datagrams_of_at_most_1460():
    data = bytes(range(256)) * 20
    parts = packetise(data)
    assert b"".join(parts) == data and max(map(len, parts)) <= 1460 and len(parts) == math.ceil(len(data) / 1460)
    with pytest.raises(ValueError):
        packetise(data, 0)


def test_encoder_starts_on_idr_with_sps_pps_one_access_unit_per_frame_and_trailing_aud():
    enc = H264Encoder(640, 480, fps=30, gop=10)
    try:
        aus = [enc.encode(_scene(i)) for i in range(12)]
        enc.request_keyframe()
        forced = enc.encode(_scene(12))
    finally:
        enc.close()
    first = [nal_type(n) for n in split_nals(aus[0])]
    assert first[:2] == [NAL_SPS, NAL_PPS] and NAL_IDR in first
    for au in aus + [forced]:
        types = [nal_type(n) for n in split_nals(au)]
        assert au.endswith(AUD) and types[-1] == NAL_AUD and types.count(NAL_AUD) == 1
        assert NAL_IDR in types or 1 in types  # exactly one coded picture's slices
    assert NAL_IDR in [nal_type(n) for n in split_nals(aus[10])]  # gop 10: IDR again, with SPS/PPS
    assert NAL_SPS in [nal_type(n) for n in split_nals(aus[10])]
    assert NAL_IDR not in [nal_type(n) for n in split_nals(aus[5])]
    assert NAL_IDR in [nal_type(n) for n in split_nals(forced)]


def test_stamp_survives_encoding_and_decoding():
    import av

    enc = H264Encoder(640, 480, fps=30)
    dec = av.CodecContext.create("h264", "r")
    values = [0, 1, 0xABCDEF, 123456, 0xFFFFFF]
    got = []
    try:
        for i, v in enumerate(values):
            img = _scene(i).copy()
            embed_stamp(img, v)
            for pkt in dec.parse(enc.encode(img)):
                for frame in dec.decode(pkt):
                    got.append(read_stamp(frame.to_ndarray(format="rgb24")))
    finally:
        enc.close()
    assert got == values  # the trailing AUD lets the parser hand over each frame at once
    assert read_stamp(np.zeros((480, 640, 3), np.uint8)) is None  # all-zero fails the check


# ------------------------------------------------------------------ faults


def test_builtin_profiles_load_and_none_is_clean():
    for name in BUILTIN:
        prof = load_profile(name)
        assert prof.name == name
    assert not load_profile("none").tello.any
    assert load_profile("lossy").tello.drop_commands > 0


def test_profile_file_toml_and_json_with_motive_section(tmp_path):
    toml = tmp_path / "p.toml"
    toml.write_text('seed = 5\n[tello]\ndrop_state = 0.5\nerror_commands = ["takeoff"]\n'
                    'video_freeze = { after_s = 1.0, duration_s = 2.0, mode = "repeat" }\n'
                    '[motive]\ntracking_lost = 0.1\n')
    p = load_profile(str(toml))
    assert p.seed == 5 and p.tello.seed == 5 and p.tello.drop_state == 0.5
    assert p.tello.error_commands == ("takeoff",) and p.tello.video_freeze.mode == "repeat"
    assert p.motive == {"tracking_lost": 0.1}
    js = tmp_path / "p.json"
    js.write_text(json.dumps({"tello": {"link_loss": {"after_s": 3, "duration_s": 1}}}))
    assert load_profile(str(js), seed=9).tello.link_loss.after_s == 3.0


@pytest.mark.parametrize("data,needle", [
    ({"tello": {"drop_statez": 0.1}}, "[tello] unknown key 'drop_statez' (did you mean 'drop_state'?)"),
    ({"tello": {"drop_state": 1.5}}, "[tello] key 'drop_state' must be within 0..1, got 1.5"),
    ({"tello": {"drop_state": "a lot"}}, "[tello] key 'drop_state' must be a number, got 'a lot'"),
    ({"tello": {"video_freeze": {"after_s": 1, "mode": "melt"}}},
     "[tello.video_freeze] key 'mode' must be one of stall, repeat, got 'melt'"),
    ({"tello": {"link_loss": {"after": 1}}}, "[tello.link_loss] unknown key 'after'"),
    ({"telo": {}}, "unknown key 'telo' (did you mean 'tello'?)"),
    ({"drone": {"speed": 0.03}}, "[drone] unknown key 'speed'"),
    ({"drone": {"speed_per_unit": 0}}, "[drone] key 'speed_per_unit' must be within 0.001..0.2 m/s, got 0"),
    ({"drone": 0.03}, "key 'drone' must be a table, got 0.03"),
    # NaN, inf and probabilities above 1 are refused wherever they appear (TOML and JSON both read nan)
    ({"drone": {"speed_per_unit": math.nan}}, "[drone] key 'speed_per_unit' must be a finite number, got nan"),
    ({"drone": {"tau_horizontal": math.inf}}, "[drone] key 'tau_horizontal' must be a finite number, got inf"),
    ({"tello": {"reply_delay_s": -math.inf}}, "[tello] key 'reply_delay_s' must be a finite number, got -inf"),
    ({"tello": {"error_rate": 1.5}}, "[tello] key 'error_rate' must be within 0..1, got 1.5"),
    ({"tello": {"drop_video": -0.1}}, "[tello] key 'drop_video' must be within 0..1, got -0.1"),
    ({"tello": {"battery_sag": {"percent": 150}}},
     "[tello.battery_sag] key 'percent' must be within 0..100 %, got 150"),
    ({"tello": {"link_loss": {"duration_s": math.nan}}}, "[tello.link_loss] key 'duration_s' must be a finite number"),
    ({"tello": {"link_loss": 5}}, "[tello] key 'link_loss' must be a table, got 5"),
    ({"tello": {"error_commands": "takeoff"}}, "[tello] key 'error_commands' must be a list of strings, got 'takeoff'"),
    ({"tello": {"error_commands": [" "]}}, "[tello] key 'error_commands' must be a list of command names"),
    ({"tello": {"seed": 1.5}}, "[tello] key 'seed' must be a whole number, got 1.5"),
    ({"seed": -1}, "key 'seed' must be >= 0, got -1"),
    ({"motive": 3}, "key 'motive' must be a table, got 3"),
])
def test_bad_profiles_name_the_source_and_key(data, needle):
    with pytest.raises(FaultProfileError) as e:
        parse_profile(data, "faults.toml")
    assert str(e.value).startswith("faults.toml: ") and needle in str(e.value) and "\n" not in str(e.value)


def test_a_nan_in_a_profile_file_is_refused_with_the_file_and_key(tmp_path):
    toml = tmp_path / "drone.toml"
    toml.write_text("[drone]\nspeed_per_unit = nan\n")
    with pytest.raises(FaultProfileError, match=r"drone.toml: \[drone\] key 'speed_per_unit' must be a finite number"):
        load_profile(str(toml))
    js = tmp_path / "p.json"
    js.write_text('{"tello": {"drop_state": NaN}}')
    with pytest.raises(FaultProfileError, match=r"p.json: \[tello\] key 'drop_state' must be a finite number"):
        load_profile(str(js))
    js.write_bytes(b"\xff\xfe{}")
    with pytest.raises(FaultProfileError, match="p.json: cannot be read as JSON"):
        load_profile(str(js))


def test_drone_section_varies_the_twins_motion_and_nothing_else():
    from sim.twin import MotionParams

    p = parse_profile({"drone": {"speed_per_unit": 0.03, "yaw_rate_per_unit_deg": 2.0}}, "d.toml")
    m = MotionParams().varied(p.drone)
    assert m.rc_scale.speed_per_unit == 0.03 and m.rc_scale.yaw_rate_per_unit == pytest.approx(math.radians(2.0))
    assert m.rc_scale.vertical_per_unit == MotionParams().rc_scale.vertical_per_unit
    assert m.tau_horizontal == MotionParams().tau_horizontal and not p.tello.any
    assert MotionParams().varied(load_profile("none").drone) == MotionParams()
    assert MotionParams().varied(load_profile("slow-drone").drone).rc_scale.speed_per_unit == 0.03


def test_missing_profile_names_the_builtins():
    with pytest.raises(FaultProfileError, match="lossy"):
        load_profile("no-such-profile")


def test_injector_is_seeded_and_kinds_are_independent():
    f = TelloFaults(seed=3, drop_commands=0.5, drop_state=0.5)
    a, b = TelloFaultInjector(f), TelloFaultInjector(f)
    da = [a.drop_command("x") for _ in range(200)]
    assert da == [b.drop_command("x") for _ in range(200)]
    assert 60 < sum(da) < 140
    # drawing state drops in between does not change the command draws
    c = TelloFaultInjector(f)
    dc = []
    for _ in range(200):
        c.drop_state()
        dc.append(c.drop_command("x"))
    assert dc == da
    assert TelloFaultInjector(TelloFaults(seed=4, drop_commands=0.5)).drop_command("x") in (True, False)


def test_injector_windows_errors_and_sag():
    inj = TelloFaultInjector(parse_profile({"tello": {
        "error_commands": ["takeoff"], "video_freeze": {"after_s": 1.0, "duration_s": 2.0},
        "link_loss": {"after_s": 5.0}, "battery_sag": {"after_s": 1.0, "percent": 10.0, "per_minute": 60.0},
        "reply_delay_s": 0.2}}, "t").tello)
    assert inj.error_reply("takeoff") == "error" and inj.error_reply("land") is None
    assert [inj.video_freeze(t) for t in (None, 0.5, 1.5, 3.5)] == [None, None, "stall", None]
    assert [inj.link_down(t) for t in (None, 4.9, 5.1, 500.0)] == [False, False, True, True]
    assert inj.battery_offset(0.5) == 0.0 and inj.battery_offset(2.0) == pytest.approx(11.0)
    assert inj.reply_delay() == pytest.approx(0.2)
