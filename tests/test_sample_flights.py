"""The sample flights in flights/: recorded with `fly --sim` (their metadata says so), replayed by the replayer.

flights/README.md says how each was recorded; one ends in a failsafe (the video freezes in flight).
"""

import subprocess
import sys
from pathlib import Path

import pytest

from tello_npe.flight.log import read_flight_log

FLIGHTS = Path(__file__).resolve().parents[1] / "flights"
SAMPLES = sorted(FLIGHTS.glob("example-*.mcap"))
NOMINAL = Path(__file__).resolve().parents[1] / "models" / "npe_nominal.onnx"


def test_there_are_samples_and_one_has_a_failsafe():
    assert len(SAMPLES) >= 2, SAMPLES
    events = []
    for path in SAMPLES:
        log = read_flight_log(path, {"/supervisor"})
        events += [m.data for m in log.topic("/supervisor")]
    reasons = " ".join(str(e.get("reason", "")) for e in events)
    assert "video" in reasons, "no sample shows the video failsafe"


@pytest.mark.parametrize("path", SAMPLES, ids=[p.stem for p in SAMPLES])
def test_each_sample_was_recorded_in_the_twin_and_replays(path):
    log = read_flight_log(path)
    assert log.complete and log.error is None
    assert log.meta("flight", "sim"), "a sample's metadata must say it was flown in the twin"
    out = subprocess.run([sys.executable, "-m", "tello_npe", "replay", str(path)], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert "Traceback" not in out.stderr and "outcome" in out.stdout.lower()


def test_another_policy_on_a_sample():
    out = subprocess.run([sys.executable, "-m", "tello_npe", "replay", str(SAMPLES[0]), "--model", str(NOMINAL)],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "agree" in out.stdout.lower()


# -- replay --plot / --twin / --video on the samples -------------------------------------------------------

# The twin's open-loop replay of each sample's logged commands, against its logged mocap path (measured: lab
# mean 1.1 cm, max 3.3 cm, end 1.8 cm; video-freeze mean 0.5 cm, max 2.4 cm, end 0.0 cm: the rig's
# command-to-pose delays). A replay that lost the commands, the start or the timing would be metres off: the lab
# sample with its rc zeroed ends 5.2 m away.
TWIN_BOUNDS_M = {"example-lab": (0.03, 0.08, 0.05), "example-video-freeze": (0.02, 0.06, 0.03)}  # mean, max, end
PNG = b"\x89PNG\r\n\x1a\n"


def _png_size(path: Path) -> tuple[int, int]:
    blob = path.read_bytes()
    assert blob[:8] == PNG, f"{path} is not a PNG"
    assert blob[12:16] == b"IHDR"
    return int.from_bytes(blob[16:20], "big"), int.from_bytes(blob[20:24], "big")


@pytest.mark.parametrize("path", SAMPLES, ids=[p.stem for p in SAMPLES])
def test_each_sample_plots_and_replays_in_the_twin(path, tmp_path):
    import json
    import math

    out = subprocess.run([sys.executable, "-m", "tello_npe", "replay", str(path), "--plot", str(tmp_path), "--twin",
                          "--json"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "Traceback" not in out.stderr
    report = json.loads(out.stdout)
    names = {Path(p).name for p in report["outputs"]}
    assert names == {f"{path.stem}.{k}.png" for k in ("trajectory", "timeseries", "twin")}
    for p in report["outputs"]:
        w, h = _png_size(Path(p))
        assert 900 <= w <= 4000 and 700 <= h <= 4000, (p, w, h)
        assert Path(p).stat().st_size > 40_000  # drawn, not blank
    err = report["twin_replay"]["error"]
    mean, worst, end = TWIN_BOUNDS_M[path.stem]
    assert all(math.isfinite(err[k]) for k in ("mean_m", "max_m", "end_m", "rms_m"))
    assert err["mean_m"] < mean and err["max_m"] < worst and err["end_m"] < end, err
    assert report["twin_replay"]["phase"] == "landed" and report["twin_replay"]["crash"] is None


def test_the_lab_sample_with_its_commands_zeroed_is_far_off():
    """The bound above means something: the same replay with the rc values zeroed (takeoff and land kept)
    hovers at the start and lands there, metres from where the logged flight went."""
    from sim.open_loop import replay_log
    from tello_npe.arena import load_arena

    data = read_flight_log(FLIGHTS / "example-lab.mcap")
    real = replay_log(data, load_arena("lab"))
    zero = replay_log(data, load_arena("lab"), zero_rc=True)
    assert zero.stats["end_m"] > 4.0 and zero.stats["mean_m"] > 1.5
    assert zero.stats["mean_m"] > 50 * real.stats["mean_m"]


def test_the_video_freeze_sample_as_a_video(tmp_path):
    import av
    import numpy as np

    path = FLIGHTS / "example-video-freeze.mcap"
    video = tmp_path / "freeze.mp4"
    out = subprocess.run([sys.executable, "-m", "tello_npe", "replay", str(path), "--video", str(video)],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert f"wrote {video}" in out.stdout
    logged = read_flight_log(path, {"/camera/image"}).topic("/camera/image")
    with av.open(str(video)) as c:
        times = np.array([float(f.time) for f in c.decode(video=0)])
    assert len(times) == len(logged) == 172
    stall = np.diff([m.log_time for m in logged]).max() / 1e9  # the frozen video: 3.2 s without a frame
    assert np.diff(times).max() == pytest.approx(stall, abs=0.002) and stall > 3.0


def test_a_sample_summary_is_in_words():
    out = subprocess.run([sys.executable, "-m", "tello_npe", "replay", str(FLIGHTS / "example-lab.mcap")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert "{" not in text and "'rc'" not in text
    for words in ("outcome      success", "distance     9.80 m flown", "energy       battery 99 % at the start",
                  "clearance    0.36 m", "events       goal reached once", "loop         277 policy decisions at",
                  "latency      frame arrival to rc sent: median 5.5 ms"):
        assert words in text, words
