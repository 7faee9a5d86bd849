"""`tello-npe twin` in its own process, flown by a plain djitellopy script (the issue's "done when")."""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import time

import pytest

import tello_fixtures

pytestmark = pytest.mark.tello

HOST = "127.0.0.4"


def _start_launcher(host: str, **popen_kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "sim.launcher", "--arena", "lab", "--tello", f"{host}:9889",
                             "--duration", "60"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"), **popen_kw)


def _read_until_ready(proc: subprocess.Popen, timeout: float = 30.0) -> str:
    """The launcher's output up to its "Stopping after" line (it handles Ctrl-C from then on)."""
    lines = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        if line.startswith("Stopping after"):
            break
    return "".join(lines)


def _interrupt(proc: subprocess.Popen) -> str:
    """Ctrl-C, then the rest of its output; killed if it has not stopped 15 s later."""
    try:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=15)
        return out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def test_plain_djitellopy_script_flies_the_twin_through_the_launcher():
    from djitellopy import Tello

    tello_fixtures._wait_for_djitellopy_ports()
    proc = _start_launcher(HOST)
    try:
        text = _read_until_ready(proc)
        assert f'tello.address = ("{HOST}", 9889)' in text, text

        # --- the plain script: nothing in it knows about the twin -----------------------
        tello = Tello(host=HOST, retry_count=1)
        tello.address = (HOST, 9889)
        tello_fixtures._ended.append(tello)  # see tello_fixtures: keep it from a late __del__
        tello.connect()
        tello.streamon()
        reader = tello.get_frame_read()
        tello.takeoff()
        height = tello.get_height()
        tello.send_rc_control(0, 20, 0, 0)
        time.sleep(1.0)
        tello.send_rc_control(0, 0, 0, 0)
        frame = reader.frame
        speed = tello.get_speed_x()
        tello.land()
        tello.end()
        # -------------------------------------------------------------------------------
        tello_fixtures.release_frame_readers()
        assert frame.shape == (720, 960, 3)
        assert 85 <= height <= 125 and speed >= 3
    finally:
        out = _interrupt(proc)
    assert proc.returncode == 0, out
    assert "Stopped:" in out and "(2 rc)" in out, out


def test_ctrl_c_stops_the_launcher_even_when_started_with_sigint_ignored():
    """A background job of a non-interactive shell (nohup, `&` in CI scripts) inherits SIGINT ignored."""
    proc = _start_launcher("127.0.0.5", preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        _read_until_ready(proc)
    finally:
        out = _interrupt(proc)
    assert proc.returncode == 0 and "Stopped:" in out, out


def test_bench_runs_and_reports_its_figures():
    """A smoke run of the benchmark (its numbers are measured by `python -m sim.bench_tello`, not asserted)."""
    from sim.bench_tello import main as bench_main

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert bench_main(["--seconds", "2", "--warmup", "0.5", "--json", "--host", "127.0.0.5"]) == 0
    result = json.loads(buf.getvalue().splitlines()[0])
    assert result["frame_shape"] == [720, 960, 3] and result["unreadable_stamps"] == 0
    assert result["frames_measured"] > 10 and result["latency_ms_p50"] > 0 and result["mock_cpu_cores"] > 0


def test_the_launcher_takes_surprises_a_camera_and_a_video_delay(tmp_path):
    """`tello-npe twin --surprise 2 --camera FILE --video-latency S --video-jitter S` (no djitellopy needed)."""
    cam = tmp_path / "camera.toml"
    cam.write_text("[camera]\ndiagonal_fov_deg = 66.0\npitch_deg = -11.0\n")
    proc = subprocess.run([sys.executable, "-m", "sim.launcher", "--arena", "lab", "--tello", "127.0.0.6:9889",
                           "--surprise", "2", "--camera", str(cam), "--video-latency", "0.12",
                           "--video-jitter", "0.03", "--duration", "0.5"],
                          capture_output=True, text=True, timeout=60, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout
    assert "0.12 s late (+0..0.03 s)" in out, out
    assert f"Camera {cam}: 66 deg diagonal, pitch -11 deg." in out
    line = next(x for x in out.splitlines() if "surprise obstacle(s) not in the arena file" in x)
    assert line.startswith("2 surprise") and line.count(" m") == 2
    bad = subprocess.run([sys.executable, "-m", "sim.launcher", "--surprise", "-1"], capture_output=True, text=True)
    assert bad.returncode == 2 and "must be >= 0" in bad.stderr
