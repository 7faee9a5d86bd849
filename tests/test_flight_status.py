"""The live status line: words, the most important first, cut to the terminal's width."""

from tello_npe.flight.fly import StatusFields, status_line

FULL = StatusFields(state="FLYING", reason="policy: forward 1.0, lateral -0.5", distance=3.24, velocity=(1.0, -0.5),
                    decision_ms=2.13, loop_hz=30, battery=87.0, pose_age_ms=12.0)


def test_an_80_column_terminal_gets_one_line_with_the_essentials():
    line = status_line(FULL, 79)
    assert len(line) <= 79 and "\n" not in line
    assert line.startswith("FLYING | goal 3.2 m | fwd +1.0 lat -0.5 m/s")
    assert "decision 2.1 ms" in line


def test_a_wide_terminal_gets_every_field_and_the_reason():
    line = status_line(FULL, 200)
    for part in ("decision 2.1 ms", "loop 30 Hz", "battery 87%", "pose age 12 ms", "policy: forward 1.0"):
        assert part in line


def test_a_narrow_terminal_drops_the_optional_fields_first():
    line = status_line(FULL, 50)
    assert len(line) <= 50 and line.startswith("FLYING | goal 3.2 m") and "battery" not in line


def test_unknown_fields_are_left_out_not_shown_as_dashes():
    line = status_line(StatusFields("PREFLIGHT", "waiting for pose", None, None, None, 0, None, None), 80)
    assert line.startswith("PREFLIGHT | loop 0 Hz") and "goal" not in line and "waiting for pose" in line


def test_a_flight_never_overwrites_an_existing_log(tmp_path):
    import subprocess
    import sys

    old = tmp_path / "flight.mcap"
    old.write_bytes(b"an earlier flight")
    out = subprocess.run([sys.executable, "-m", "tello_npe", "fly", "--sim", "--goal", "box", "--arena", "lab",
                          "--log", str(old)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "the file exists" in out.stderr and "Traceback" not in out.stderr
    assert old.read_bytes() == b"an earlier flight"
