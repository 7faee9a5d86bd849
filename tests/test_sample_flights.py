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
