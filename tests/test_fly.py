"""`tello-npe fly --sim` end to end: djitellopy over UDP to the mock Tello, NatNet over UDP from the
simulated Motive to the bridge, poses over Zenoh; the log decoded and checked, the twin's ground truth
checked, failsafes under faults, signals, SIGKILL, preflight refusals.

Each flight runs as its own process (signals are part of what is tested). Where the kernel allows it,
each runs in a fresh network namespace (`unshare -rn`) so that djitellopy's host-wide UDP ports and the
test's loopback addresses (127.0.0.20) never meet another test's; otherwise the flight waits for the
ports to be free.

The policy is `tello_npe.flight.reference_policy`: an ONNX model with a card, exactly like an exported
one, that steers by the goal vector and ignores the camera. It tests the flight, not the learning; so
the flights below go where a straight line is clear of obstacles.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sim.ports import wait_for_djitellopy_ports
from tello_npe.flight import log as flog
from tello_npe.flight.log import read_flight_log

pytestmark = pytest.mark.tello

ROOT = Path(__file__).resolve().parents[1]
def open_arena(jitter: float = 0.2, radius: float = 1.0) -> str:
    """The lab's room without obstacles, as TOML: start at (-3, 0) jittered by `jitter`, goal `box` at (3, 0)."""
    return f"""
name = "open"
description = "the lab's room without obstacles"
[bounds]
min = [-4.0, -3.5, 0.0]
max = [4.0, 3.5, 4.0]
[start]
position = [-3.0, 0.0]
yaw_deg = 0.0
jitter = {jitter}
[goals.box]
position = [3.0, 0.0, 0.5]
radius = {radius}
size = [0.5, 0.5, 0.5]
[safety]
geofence_margin = 0.3
"""


OPEN_ARENA = open_arena()


def _netns_ok() -> bool:
    if not shutil.which("unshare") or not shutil.which("ip"):
        return False
    r = subprocess.run(["unshare", "-rn", "sh", "-c", "ip link set lo up"], capture_output=True)
    return r.returncode == 0


NETNS = _netns_ok()


def _wait_for_ports(timeout: float = 60.0) -> None:
    busy = wait_for_djitellopy_ports(timeout)
    if busy:
        pytest.fail(f"UDP ports {busy} held by another process (djitellopy needs them)")


def start_fly(*args: str, sim: bool = True) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "tello_npe.cli", "fly", *(["--sim"] if sim else []), "--quiet", *args]
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONFAULTHANDLER="1")
    if NETNS:
        cmd = ["unshare", "-rn", "sh", "-c", 'ip link set lo up && exec "$@"', "sh", *cmd]
    else:
        _wait_for_ports()
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish(proc: subprocess.Popen, timeout: float = 120) -> tuple[int, str, str, dict | None]:
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"fly did not finish in {timeout} s\n{err[-3000:]}")
    twin = None
    for line in err.splitlines():
        if line.startswith("twin: "):
            twin = json.loads(line[len("twin: "):])
    return proc.returncode, out, err, twin


def fly(*args: str, timeout: float = 120):
    return finish(start_fly(*args), timeout)


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    from tello_npe.flight.reference_policy import build

    d = tmp_path_factory.mktemp("fly")
    model = build(d / "models" / "seeker.onnx")
    arena = d / "open.toml"
    arena.write_text(OPEN_ARENA)
    return {"dir": d, "model": str(model), "open": str(arena)}


def changes(data) -> list:
    """The supervisor's transitions (its log also has event-only records)."""
    return [m for m in data.topic(flog.SUPERVISOR) if m.data.get("changed")]


def states(data) -> list[str]:
    return [m.data["state"] for m in changes(data)]


def reasons(data, state: str) -> list[str]:
    return [m.data["reason"] for m in changes(data) if m.data["state"] == state]


def wait_for_state(proc: subprocess.Popen, log_path: Path, state: str, timeout: float = 40.0) -> None:
    """Poll the (flushing) log until the supervisor reports `state`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        if log_path.exists():
            try:
                data = read_flight_log(log_path, topics={flog.SUPERVISOR})
                if state in states(data):
                    return
            except flog.FlightLogError:
                pass
        time.sleep(0.2)
    pytest.fail(f"no {state} within {timeout} s")


# -- flights that reach the goal ------------------------------------------------------------------------


@pytest.mark.slow
def test_lab_flight_reaches_the_goal_lands_and_logs_everything(work, capsys):
    log_path = work["dir"] / "lab.mcap"
    code, out, err, twin = fly("--arena", "lab", "--goal=-1.5,-2.5", "--model", work["model"], "--seed", "0",
                               "--log", str(log_path))
    assert code == 0, err[-3000:]
    assert out.startswith("outcome: success") and str(log_path) in out
    # the twin agrees: landed, no crash, within the goal radius (0.5 m) of the goal
    assert twin["phase"] == "landed" and not twin["crashed"] and twin["flew"]
    assert ((twin["position"][0] + 1.5) ** 2 + (twin["position"][1] + 2.5) ** 2) ** 0.5 < 0.5
    assert twin["min_wall_distance"] > 0.3 and twin["mock"]["rc"] > 50

    data = read_flight_log(log_path)
    assert data.complete and data.error is None
    seq = states(data)
    assert seq[:1] == ["PREFLIGHT"] and seq[-1] == "LANDED"
    for s in ("TAKING_OFF", "FLYING", "HOLDING", "LANDING"):
        assert s in seq
    assert "goal reached" in reasons(data, "HOLDING")
    assert data.summary["outcome"] == "success" and data.summary["distance_m"] > 2.0
    # a flight of over 2 m at about 1 m/s takes a dozen or more of the policy's 0.3 s steps
    assert data.summary["latency_ms_p50"] is not None and data.summary["decisions"] > 10
    assert data.summary["decisions"] == len(data.topic(flog.POLICY))
    assert data.meta("flight", "twin") is True and data.meta("flight", "model_card")["sha256"]
    assert data.meta("flight", "config")["supervisor"]["pose_hold_age"] == 0.3
    assert data.meta("flight", "observation")["goal_stack"] == 1  # the reference takes the newest goal vector
    for topic in (flog.CAMERA, flog.OBSERVATION, flog.POLICY, flog.RC, flog.TELLO_STATE, flog.pose_topic("tello1")):
        assert data.topic(topic), topic
    kinds = {m.data["kind"] for m in data.topic(flog.RC)}
    assert {"takeoff", "rc", "hover", "land"} <= kinds
    assert flog.decode_jpeg(data.topic(flog.CAMERA)[-1].data).ndim == 3
    pol = data.topic(flog.POLICY)[10].data
    assert len(pol["q_forward"]) == 5 and len(pol["stack_ns"]) == 4 and pol["finite"] is True
    # the policy's episode starts in the air: its first frame fills the first decision's stack, as in training
    # (no frame of the ground or the climb), and every later stack holds no frame older than that one
    first = data.topic(flog.POLICY)[0].data["stack_ns"]
    assert len(set(first)) == 1 and first[0] == data.topic(flog.POLICY)[0].data["frame_ns"]
    assert min(min(m.data["stack_ns"]) for m in data.topic(flog.POLICY)) == first[0]

    # replay: the same model on the logged inputs chooses exactly the logged actions
    from tello_npe import cli

    assert cli.main(["replay", str(log_path), "--model", work["model"], "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    a = report["agreement"]
    assert a["observations"] == "exact logged inputs" and a["skipped"] == 0
    assert a["both"] == 1.0 and a["decisions"] == len(data.topic(flog.POLICY))
    assert report["outcome"] == "success" and report["min_clearance_m"] > 0.5

    # calibrate: the twin's default drone answers 0.04 m/s per horizontal rc unit, what the flight assumed
    from tello_npe.flight.calibrate import calibrate

    cal = calibrate([log_path])
    assert cal["horizontal_per_unit"] == pytest.approx(0.04, rel=0.08), cal
    assert cal["flown_with_rc_speed_per_unit"] == 0.04


@pytest.mark.slow
def test_calibrate_measures_a_slow_drone_and_its_calibrated_config_flies_it(work, capsys):
    """The `slow-drone` twin moves 0.03 m/s per rc unit. Flown with the rc scale that says so, the rc sent is
    the velocity over 0.03, and calibrating from that flight measures 0.03 again: the drone moved as asked."""
    cfg = work["dir"] / "slow.toml"
    cfg.write_text("[flight]\nrc_speed_per_unit = 0.03\n")
    log_path = work["dir"] / "slow.mcap"
    code, out, err, twin = fly("--arena", "lab", "--goal=-1.5,-2.5", "--model", work["model"], "--seed", "0",
                               "--faults", "slow-drone", "--config", str(cfg), "--log", str(log_path))
    assert code == 0, err[-3000:]
    data = read_flight_log(log_path)
    sent = [m.data for m in data.topic(flog.RC) if m.data["kind"] == "rc"]
    assert sent and all(r["rc"][1] == max(-100, min(100, round(r["velocity"][0] / 0.03))) for r in sent)
    from tello_npe import cli

    assert cli.main(["calibrate", str(log_path), "--json"]) == 0
    cal = json.loads(capsys.readouterr().out)
    assert cal["horizontal_per_unit"] == pytest.approx(0.03, rel=0.08), cal
    assert cal["flown_with_rc_speed_per_unit"] == 0.03
    assert cal["suggested_flight_settings"]["rc_speed_per_unit"] == pytest.approx(0.03, rel=0.08)
    assert cal["fits"]["vertical"]["per_unit"] is None  # altitude held: not commanded enough to measure


@pytest.mark.slow
def test_goal_box_is_the_live_rigid_body(work):
    log_path = work["dir"] / "box.mcap"
    code, out, err, twin = fly("--arena", work["open"], "--goal", "box", "--model", work["model"], "--seed", "1",
                               "--log", str(log_path))
    assert code == 0, err[-3000:]
    assert twin["phase"] == "landed" and twin["goal_distance"] < 1.0
    data = read_flight_log(log_path)
    boxes = data.topic(flog.pose_topic("box"))
    assert boxes and abs(boxes[-1].data.pose.position.x - 3.0) < 0.01


@pytest.mark.slow
def test_geofence_holds_with_a_wide_margin(work):
    cfg = work["dir"] / "fence.toml"
    cfg.write_text("[supervisor]\ngeofence_margin = 1.0\n")
    log_path = work["dir"] / "fence.mcap"
    # the goal sits on the fence's corner (x <= 3.0, y >= -2.5): the seeker pushes toward the walls
    code, out, err, twin = fly("--arena", work["open"], "--goal=2.9,-2.4", "--model", work["model"],
                               "--config", str(cfg), "--log", str(log_path))
    assert code == 0, err[-3000:]
    data = read_flight_log(log_path)
    events = [e for m in data.topic(flog.SUPERVISOR) for e in m.data.get("events", [])]
    assert "geofence clamp" in events and not any("breach" in e for e in events)
    assert twin["min_wall_distance"] > 1.0 - 0.1  # never past the fence's breach tolerance
    assert data.summary["clamped_commands"] > 0


# -- failsafes under faults ------------------------------------------------------------------------------


def _profile(work, name: str, text: str) -> str:
    path = work["dir"] / f"{name}.toml"
    path.write_text(text)
    return str(path)


def _faulted_flight(work, name: str, faults: str):
    """A flight in the open arena to (3, 0) with the fault profile `faults`: exit code, stderr, twin, log path."""
    log_path = work["dir"] / f"{name}.mcap"
    code, out, err, twin = fly("--arena", work["open"], "--goal=3.0,0.0", "--model", work["model"], "--faults",
                               _profile(work, name, faults), "--log", str(log_path))
    return code, err, twin, log_path


@pytest.mark.slow
def test_pose_lost_hovers_then_lands(work):
    code, err, twin, log_path = _faulted_flight(work, "poselost", "[motive]\ntracking_lost_ms = 4000\n"
                                                "tracking_lost_after_s = 7.0\ntracking_lost_bodies = ['tello1']\n")
    assert code == 1, err[-3000:]
    data = read_flight_log(log_path)
    seq = states(data)
    i = seq.index("HOLDING")
    assert "pose stale" in reasons(data, "HOLDING")[0] and seq[i + 1] == "LANDING"
    assert "drone pose lost" in reasons(data, "LANDING")[0]
    assert data.summary["outcome"].startswith("aborted: drone pose lost")
    assert twin["phase"] == "landed" and not twin["crashed"]


@pytest.mark.slow
def test_video_freeze_hovers_and_the_flight_goes_on(work):
    code, err, twin, log_path = _faulted_flight(
        work, "freeze", "[tello]\nvideo_freeze = { after_s = 5.0, duration_s = 2.0, mode = 'stall' }\n")
    assert code == 0, err[-3000:]
    data = read_flight_log(log_path)
    holds = reasons(data, "HOLDING")
    assert any(r.startswith("video stalled") for r in holds) and "goal reached" in holds
    seq = states(data)
    stall = next(i for i, m in enumerate(changes(data)) if m.data["reason"].startswith("video stalled"))
    assert seq[stall + 1] == "FLYING"  # it resumed
    assert twin["phase"] == "landed"
    # no two decisions on one frame: the frozen picture is decided on once, not again at every step
    frames = [m.data["frame_ns"] for m in data.topic(flog.POLICY)]
    assert len(frames) == len(set(frames)) and len(frames) > 10


@pytest.mark.slow
def test_a_decision_the_supervisor_holds_carries_no_latency(work):
    # The campaign's video-freeze: the picture stalls during the climb, so the first decision in the air is made
    # on a frame more than a second old, and the supervisor hovers instead of flying it. Its latency was logged
    # (1.26 s, the campaign's "worst latency") although no rc carried that decision.
    code, err, twin, log_path = _faulted_flight(
        work, "climbfreeze", "[tello]\nvideo_freeze = { after_s = 2.0, duration_s = 3.0 }\n")
    data = read_flight_log(log_path)
    assert any(r.startswith("video") for r in reasons(data, "HOLDING") + reasons(data, "LANDING")), err[-3000:]
    stamped = [m.data for m in data.topic(flog.RC) if m.data["latency_ms"] is not None]
    assert all(d["kind"] == "rc" for d in stamped), [d for d in stamped if d["kind"] != "rc"][:3]
    assert twin["phase"] == "landed" and not twin["crashed"]


@pytest.mark.slow
def test_a_lost_takeoff_is_sent_again_and_the_flight_goes_on(work):
    # The Wi-Fi eats the first `takeoff`: the drone never heard it and stays at height 0, so the link sends it
    # again (before, the flight waited out its 15 s and aborted: 4 of 20 lossy campaign flights).
    code, err, twin, log_path = _faulted_flight(work, "losttakeoff", "[tello]\nlose_first = ['takeoff']\n")
    assert code == 0, err[-3000:]
    data = read_flight_log(log_path)
    assert "FLYING" in states(data) and data.summary["outcome"].startswith("success")
    assert twin["phase"] == "landed" and not twin["crashed"]


@pytest.mark.slow
def test_lost_link_lands_and_keeps_trying(work):
    code, err, twin, log_path = _faulted_flight(work, "linkloss",
                                                "[tello]\nlink_loss = { after_s = 5.0, duration_s = 2.0 }\n")
    assert code == 1, err[-3000:]
    data = read_flight_log(log_path)
    assert reasons(data, "LANDING")[0].startswith("no Tello state")
    lands = [m for m in data.topic(flog.RC) if m.data["kind"] == "land"]
    assert len(lands) >= 2  # the first land went into the lost link; it was sent again
    assert states(data)[-1] == "LANDED"
    assert twin["phase"] == "landed" and not twin["crashed"]


@pytest.mark.slow
def test_a_model_that_outputs_nan_is_refused_before_takeoff(work):
    """Preflight runs the model once on a synthetic observation: an all-NaN model never flies (a model that
    turns NaN only in flight lands at once: tests/test_model_check.py)."""
    from tello_npe.flight.reference_policy import build

    nan_model = build(work["dir"] / "models" / "nan.onnx", nan=True)
    log_path = work["dir"] / "nan.mcap"
    code, out, err, twin = fly("--arena", work["open"], "--goal=3.0,0.0", "--model", str(nan_model),
                               "--log", str(log_path))
    assert code == 3, err[-3000:]
    data = read_flight_log(log_path)
    assert "not finite" in data.summary["outcome"] and data.summary["outcome"].startswith("refused")
    assert not any(m.data["kind"] in ("rc", "takeoff") for m in data.topic(flog.RC))
    assert twin is not None and not twin["flew"]


# -- signals -------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_sigint_mid_flight_lands_and_the_log_is_complete(work):
    log_path = work["dir"] / "sigint.mcap"
    proc = start_fly("--arena", work["open"], "--goal=3.0,0.0", "--model", work["model"], "--log", str(log_path))
    wait_for_state(proc, log_path, "FLYING")
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    code, out, err, twin = finish(proc)
    assert code == 1, err[-3000:]
    data = read_flight_log(log_path)
    assert data.complete and states(data)[-2:] == ["LANDING", "LANDED"]
    assert reasons(data, "LANDING") == ["SIGINT received"]
    assert data.summary["outcome"] == "aborted: SIGINT received"
    assert twin["phase"] == "landed" and not twin["crashed"]
    assert "outcome: aborted: SIGINT received" in out


@pytest.mark.slow
def test_second_sigint_cuts_the_motors(work):
    log_path = work["dir"] / "sigint2.mcap"
    proc = start_fly("--arena", work["open"], "--goal=3.0,0.0", "--model", work["model"], "--log", str(log_path))
    wait_for_state(proc, log_path, "FLYING")
    proc.send_signal(signal.SIGINT)
    time.sleep(0.3)
    proc.send_signal(signal.SIGINT)
    code, out, err, twin = finish(proc)
    assert code == 1, err[-3000:]
    data = read_flight_log(log_path)
    assert data.complete and states(data)[-1] == "EMERGENCY", states(data)
    assert any(e.startswith("emergency") for e in twin["mock"]["events"]), json.dumps(twin)
    assert twin["phase"] in ("falling", "crashed", "landed"), twin


@pytest.mark.slow
def test_sigterm_lands(work):
    log_path = work["dir"] / "sigterm.mcap"
    proc = start_fly("--arena", work["open"], "--goal=3.0,0.0", "--model", work["model"], "--log", str(log_path))
    wait_for_state(proc, log_path, "FLYING")
    proc.send_signal(signal.SIGTERM)
    code, out, err, twin = finish(proc)
    data = read_flight_log(log_path)
    assert code == 1 and reasons(data, "LANDING") == ["SIGTERM received"] and twin["phase"] == "landed"


@pytest.mark.slow
def test_sigkill_leaves_a_readable_log(work):
    log_path = work["dir"] / "sigkill.mcap"
    proc = start_fly("--arena", work["open"], "--goal=3.0,0.0", "--model", work["model"], "--log", str(log_path))
    wait_for_state(proc, log_path, "FLYING")
    time.sleep(1.5)
    killed = time.time_ns()
    proc.kill()
    proc.wait(10)
    data = read_flight_log(log_path)
    assert not data.complete and data.summary is None
    assert "FLYING" in states(data)
    last = max(m.log_time for msgs in data.messages.values() for m in msgs)
    assert killed - last < 1_000_000_000  # at most the last second is missing
    assert data.topic(flog.CAMERA) and data.topic(flog.POLICY)
    from tello_npe.flight.replay import analyse

    report = analyse(data)
    assert "log ends before the flight did" in report["outcome"] and report["distance_m"] > 0.2


# -- preflight refusals ----------------------------------------------------------------------------------


def test_refuses_an_invalid_model(work):
    bad = work["dir"] / "bad.onnx"
    bad.write_bytes(b"not onnx")
    log_path = work["dir"] / "badmodel.mcap"
    code, out, err, twin = fly("--arena", "lab", "--goal", "box", "--model", str(bad), "--log", str(log_path))
    assert code == 3 and "model invalid" in out and "bad.json" in out
    assert not twin["flew"]
    data = read_flight_log(log_path)
    assert states(data)[-1] == "LANDED" and data.summary["outcome"].startswith("refused: model invalid")


def test_refuses_a_goal_outside_the_geofence(work):
    code, out, err, twin = fly("--arena", "lab", "--goal=9,0", "--model", work["model"],
                               "--log", str(work["dir"] / "far.mcap"))
    assert code == 3 and "goal at (9.00, 0.00) is outside the geofence" in out and not twin["flew"]


def test_refuses_low_battery(work):
    prof = _profile(work, "flat", "[tello]\nbattery_sag = { percent = 90.0 }\n")
    code, out, err, twin = fly("--arena", "lab", "--goal", "box", "--model", work["model"], "--faults", prof,
                               "--log", str(work["dir"] / "flat.mcap"))
    assert code == 3 and "battery" in out and "below the 25% needed to take off" in out and not twin["flew"]


def test_refuses_without_a_pose_or_video(work):
    cfg = work["dir"] / "quick.toml"
    cfg.write_text("[supervisor]\npreflight_timeout = 4.0\n")
    prof = _profile(work, "novideo", "[tello]\nvideo_freeze = { after_s = 0.0, duration_s = 600.0, mode = 'stall' }\n")
    code, out, err, twin = fly("--arena", "lab", "--goal", "box", "--model", work["model"], "--drone", "nobody",
                               "--config", str(cfg), "--faults", prof, "--log", str(work["dir"] / "blind.mcap"))
    assert code == 3 and not twin["flew"]
    assert "no fresh pose of the drone (last never)" in out and "no video" in out


@pytest.mark.slow
def test_dry_run_runs_everything_but_takeoff(work):
    log_path = work["dir"] / "dry.mcap"
    proc = start_fly("--arena", "lab", "--goal", "box", "--model", work["model"], "--dry-run", "--log", str(log_path))
    code, out, err, twin = finish(proc)  # it ends by itself after the dry run's 5 s of decisions
    assert code == 0, err[-3000:]
    assert "dry run ok" in out
    assert not twin["flew"] and twin["mock"]["rc"] == 0 and "takeoff" not in twin["mock"]["events"]
    data = read_flight_log(log_path)
    assert data.complete and data.meta("flight", "dry_run") is True
    assert data.topic(flog.POLICY)  # the policy ran on the live camera and poses
    assert not data.topic(flog.RC) or all(m.data["kind"] == "emergency" for m in data.topic(flog.RC))


def test_refuses_when_no_tello_answers(work):
    log_path = work["dir"] / "nodrone.mcap"
    proc = start_fly("--tello", "127.0.0.29", "--arena", "lab", "--goal", "box", "--model", work["model"],
                     "--log", str(log_path), sim=False)
    code, out, err, twin = finish(proc, timeout=60)
    assert code == 3, err[-2000:]
    assert "refused: the Tello at 127.0.0.29:8889 does not answer" in out
    data = read_flight_log(log_path)
    assert data.complete and data.meta("flight", "twin") is False and states(data)[-1] == "LANDED"
