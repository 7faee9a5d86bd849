"""Flight logs: a round trip through MCAP, and a writer killed with SIGKILL leaves a readable file."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from tello_npe.flight import log as flog
from tello_npe.flight.log import FlightLogError, FlightLogWriter, read_flight_log


def _frame(k: int, h: int = 72, w: int = 96) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w]
    rgb = np.stack([(x * 2 + k) % 256, (y * 3) % 256, np.full_like(x, 40 * (k % 5))], axis=-1)
    return rgb.astype(np.uint8)


def test_round_trip(tmp_path):
    path = tmp_path / "flight.mcap"
    t0 = 1_700_000_000_000_000_000
    meta = {"twin": True, "config": {"supervisor": {"pose_hold_age": 0.3}}, "model_card": {"sha256": "ab"}}
    w = FlightLogWriter(path, metadata=meta, camera_width=None)
    obs = np.arange(3 * 8 * 8, dtype=np.uint8).reshape(3, 8, 8)
    for k in range(5):
        t = t0 + k * 33_000_000
        w.camera(t, _frame(k))
        w.observation(t, obs + k)
        w.pose(t, "tello1", (k * 0.1, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0))
        w.tello_state(t, {"bat": 87, "h": 100, "tof": 98}, age_s=0.02)
        w.policy(t, {"q_forward": [0.1, 0.2, math.nan, 0.4, 0.5], "q_lateral": [0.0] * 5, "action": [3, 2],
                     "goal_features": np.array([0.5, -0.1], dtype=np.float32), "finite": False})
        w.rc(t, {"kind": "rc", "rc": [0, 12, 0, -3], "latency_ms": 1.2})
    w.supervisor(t0, {"state": "FLYING", "reason": "policy", "outcome": ""})
    w.event(t0, "goal reached", "WARNING")
    w.close(summary={"outcome": "success", "duration_s": 12.5, "distance_m": 6.1, "min_clearance_m": 0.45})

    data = read_flight_log(path)
    assert data.complete and data.error is None
    assert data.meta("flight", "twin") is True and data.meta("flight", "model_card") == {"sha256": "ab"}
    assert data.summary == {"outcome": "success", "duration_s": 12.5, "distance_m": 6.1, "min_clearance_m": 0.45}
    cams = data.topic(flog.CAMERA)
    assert len(cams) == 5 and cams[2].log_time == t0 + 2 * 33_000_000
    img = flog.decode_jpeg(cams[2].data)
    assert img.shape == (72, 96, 3)
    assert np.abs(img.astype(int) - _frame(2).astype(int)).mean() < 6  # JPEG, lossy but close
    raws = data.topic(flog.OBSERVATION)
    assert np.array_equal(flog.decode_raw(raws[4].data), obs + 4)  # lossless
    assert flog.stamp_ns(raws[4].data) == t0 + 4 * 33_000_000
    poses = data.topic(flog.pose_topic("tello1"))
    assert [round(p.data.pose.position.x, 6) for p in poses] == [0.0, 0.1, 0.2, 0.3, 0.4]
    pol = data.topic(flog.POLICY)[0].data
    assert pol["q_forward"][2] == "nan" and pol["action"] == [3, 2] and pol["goal_features"][0] == 0.5
    assert data.topic(flog.RC)[4].data["rc"] == [0, 12, 0, -3]
    assert data.topic(flog.TELLO_STATE)[0].data["fields"]["bat"] == 87
    assert data.topic(flog.SUPERVISOR)[0].data["state"] == "FLYING"
    assert data.topic(flog.EVENTS)[0].data.message == "goal reached"

    # the file is an ordinary indexed MCAP for other readers too (Foxglove, the mcap CLI)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == 5 * 6 + 2
        schemas = {s.name for s in summary.schemas.values()}
        assert {"foxglove.CompressedImage", "foxglove.RawImage", "foxglove.PoseInFrame", "foxglove.Log",
                "tello_npe.PolicyStep"} <= schemas
        assert sum(1 for _ in reader.iter_messages(topics=[flog.RC])) == 5


def test_not_a_log_is_refused_with_the_path(tmp_path):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(FlightLogError, match="x.mcap"):
        read_flight_log(bad)


def test_truncated_file_reads_up_to_the_cut(tmp_path):
    path = tmp_path / "cut.mcap"
    w = FlightLogWriter(path, metadata={"twin": True}, flush_interval=0.05)
    for k in range(40):
        w.rc(1_000 + k, {"kind": "rc", "rc": [0, k, 0, 0]})
        time.sleep(0.005)
    w.close()
    blob = path.read_bytes()
    full = read_flight_log(path)
    n_full = len(full.topic(flog.RC))
    assert n_full == 40
    previous = -1
    for cut in (len(blob) - 40, len(blob) * 3 // 4, len(blob) // 2, 200):
        part = tmp_path / f"cut{cut}.mcap"
        part.write_bytes(blob[:cut])
        data = read_flight_log(part)
        assert not data.complete and data.error
        got = [m.data["rc"][1] for m in data.topic(flog.RC)]
        assert got == list(range(len(got)))  # a prefix, in order, nothing garbled
        assert data.meta("flight", "twin") is True
        assert previous == -1 or len(got) <= previous
        previous = len(got)


WRITER = textwrap.dedent("""
    import sys, time
    import numpy as np
    from tello_npe.flight.log import FlightLogWriter
    w = FlightLogWriter(sys.argv[1], metadata={"twin": True, "note": "killed"}, flush_interval=0.5)
    frame = np.zeros((120, 160, 3), np.uint8)
    k = 0
    while True:
        t = time.time_ns()
        w.rc(t, {"kind": "rc", "rc": [0, k % 100, 0, 0], "seq": k})
        if k % 3 == 0:
            frame[:, :, 0] = k % 256
            w.camera(t, frame)
        if k == 50:
            print("writing", flush=True)
        k += 1
        time.sleep(0.01)
""")


def test_sigkill_leaves_a_readable_log_missing_at_most_its_last_second(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True,
                            cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    try:
        assert proc.stdout.readline().strip() == "writing"
        time.sleep(2.0)
        killed_at = time.time_ns()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    data = read_flight_log(path)
    assert not data.complete
    assert data.meta("flight", "note") == "killed"
    rcs = data.topic(flog.RC)
    seqs = [m.data["seq"] for m in rcs]
    assert seqs == list(range(len(seqs))) and len(seqs) > 100
    assert killed_at - rcs[-1].log_time < 1_000_000_000, (killed_at - rcs[-1].log_time) / 1e9
    cams = data.topic(flog.CAMERA)
    assert cams and flog.decode_jpeg(cams[-1].data).shape == (120, 160, 3)


# -- damaged logs: a bad chunk is skipped and reading goes on --------------------------------------------------

SAMPLE = Path(__file__).resolve().parents[1] / "flights" / "example-lab.mcap"


def _chunk_offsets(data: bytes) -> list[int]:
    out, pos = [], 8
    while pos + 9 <= len(data):
        length = int.from_bytes(data[pos + 1:pos + 9], "little")
        if data[pos] == 0x06:
            out.append(pos)
        pos += 9 + length
    return out


def _damaged_copy(tmp_path, flip_at: int, bit: int = 0x10) -> Path:
    data = bytearray(SAMPLE.read_bytes())
    data[flip_at] ^= bit
    out = tmp_path / "damaged.mcap"
    out.write_bytes(bytes(data))
    return out


def test_one_flipped_bit_in_a_chunk_skips_that_chunk_only(tmp_path):
    whole = read_flight_log(SAMPLE)
    chunks = _chunk_offsets(SAMPLE.read_bytes())
    middle = chunks[len(chunks) // 2]
    data = read_flight_log(_damaged_copy(tmp_path, middle + 200))
    n_whole, n = (sum(len(v) for v in d.messages.values()) for d in (whole, data))
    assert data.complete and data.error is None  # the footer, after the damage, was still read
    assert len(data.damage) == 1 and data.damage[0].offset == middle
    assert 0.8 * n_whole < n < n_whole
    assert "1 damaged record(s) skipped" in data.damage_note() and f"{middle:,}" in data.damage_note()


def test_a_damaged_length_field_resumes_at_the_next_chunk(tmp_path):
    chunks = _chunk_offsets(SAMPLE.read_bytes())
    data = read_flight_log(_damaged_copy(tmp_path, chunks[2] + 6, bit=0x40))  # the length now points past the end
    assert data.complete and len(data.damage) == 1
    assert data.damage[0].offset == chunks[2] and data.damage[0].offset + data.damage[0].length == chunks[3]
    assert "length points past the end" in data.damage[0].what


def test_a_cut_off_log_is_not_damage(tmp_path):
    cut = tmp_path / "cut.mcap"
    raw = SAMPLE.read_bytes()
    cut.write_bytes(raw[: len(raw) // 2])
    data = read_flight_log(cut)
    assert not data.complete and data.error == "file ends inside a record" and data.damage == []


@pytest.mark.parametrize("command", ["replay", "calibrate"])
def test_replay_and_calibrate_say_what_they_skipped_and_exit_non_zero(command, tmp_path):
    import subprocess
    import sys

    chunks = _chunk_offsets(SAMPLE.read_bytes())
    path = _damaged_copy(tmp_path, chunks[len(chunks) // 2] + 200)
    p = subprocess.run([sys.executable, "-m", "tello_npe.cli", command, str(path)], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 1, p.stderr
    assert "damaged record(s) skipped" in p.stderr and "Traceback" not in p.stderr
    clean = subprocess.run([sys.executable, "-m", "tello_npe.cli", command, str(SAMPLE)], capture_output=True,
                           text=True, timeout=120)
    assert clean.returncode == 0 and "damaged" not in clean.stderr
