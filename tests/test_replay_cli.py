"""`tello-npe replay`: the timeline and summary of a log, and another policy's agreement with it."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from tello_npe import cli
from tello_npe.flight.log import FlightLogWriter
from tello_npe.flight.summary import obstacles_to_json
from tello_npe.observation import goal_features, preprocess_frame

torch = pytest.importorskip("torch")

from tello_npe.learn import export as export_mod  # noqa: E402
from tello_npe.learn.network import NetworkConfig, QNetwork  # noqa: E402
from tello_npe.policy.runtime import Policy  # noqa: E402


def _model(tmp_path, name: str, image_size: int, seed: int):
    torch.manual_seed(seed)
    cfg = NetworkConfig(image_size=image_size, frame_stack=4)
    net = QNetwork(cfg).eval()
    run = tmp_path / "runs" / name
    run.mkdir(parents=True)
    torch.save(net.state_dict(), run / "policy.pt")
    record = {
        "method": "npe", "arena": "lab", "seed": seed, "command": "test", "settings": {}, "network": cfg.to_dict(),
        # frames 0.1 s apart, as the log below is written (the flight logs the model's frame_interval)
        "env": {"action_levels": [-1.0, -0.5, 0.0, 0.5, 1.0], "max_speed": 1.0, "step_seconds": 0.1,
                "max_steps": 200, "goal_features": {"distance_scale": 10.0}},
        "progress": {},
    }
    (run / "run.json").write_text(json.dumps(record))
    onnx_path, _ = export_mod.export(run, tmp_path / "models" / f"{name}.onnx")
    return onnx_path


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    """A log written the way the flight writes one, actions chosen by model A on real frames."""
    from tello_npe.arena import Box

    tmp = tmp_path_factory.mktemp("replay")
    model_a = _model(tmp, "a", 64, seed=1)
    model_b = _model(tmp, "b", 64, seed=2)
    model_c = _model(tmp, "c", 48, seed=3)
    policy = Policy(model_a)
    rng = np.random.default_rng(0)
    path = tmp / "flights" / "f.mcap"
    obstacles = [Box(0.0, 0.5, (0.6, 0.6, 1.8))]
    w = FlightLogWriter(path, metadata={
        "twin": True, "drone": "tello1", "arena": "lab", "goal": [2.0, 0.0, 0.5], "model": str(model_a),
        "obstacles": obstacles_to_json(obstacles), "body_radius": 0.0,
        "observation": {"image_size": 64, "frame_stack": 4, "interval": 0.1, "distance_scale": 10.0},
    })
    t0 = 1_000_000_000_000
    ms = 1_000_000
    sup = [(0, "PREFLIGHT", "waiting for no video"), (500, "TAKING_OFF", "preflight passed"),
           (1500, "FLYING", "takeoff complete"), (2500, "HOLDING", "video stalled (last frame 1.10 s ago)"),
           (2700, "FLYING", "policy"), (3500, "LANDING", "goal reached"), (4500, "LANDED", "landing confirmed")]
    for at, state, reason in sup:
        w.supervisor(t0 + at * ms, {"state": state, "reason": reason,
                                    "outcome": "success" if state in ("LANDING", "LANDED") else ""})
    stamps: list[int] = []
    frames: dict[int, np.ndarray] = {}
    for k in range(40):  # 30 Hz-ish frames from 1.5 s to 2.8 s
        t = t0 + (1500 + 33 * k) * ms
        rgb = rng.integers(0, 256, (72, 96, 3), dtype=np.uint8)
        w.camera(t, rgb)
        frames[t] = preprocess_frame(rgb, 64)
        w.observation(t, frames[t])
        stamps.append(t)
        stack = [stamps[max(0, len(stamps) - 1 - 3 * j)] for j in (3, 2, 1, 0)]  # about 0.1 s apart
        x = -1.0 + 0.075 * k
        distance, bearing = 2.0 - x, 0.0
        w.pose(t, "tello1", (x, 0.0, 1.0), (0, 0, 0, 1))
        w.pose(t, "box", (2.0, 0.0, 0.5), (0, 0, 0, 1))
        # the action comes from the exact stacked inputs, as in flight
        gf = goal_features(distance, bearing, 10.0)
        act = policy.act(np.concatenate([frames[s] for s in stack], axis=0), gf)
        w.policy(t + ms, {"stack_ns": stack, "frame_ns": t, "distance": distance, "bearing": bearing,
                          "goal_features": gf, "q_forward": act.q_forward, "q_lateral": act.q_lateral,
                          "action": [act.forward, act.lateral], "finite": True})
        w.rc(t + 2 * ms, {"kind": "rc", "rc": [0, 10, 0, 0], "latency_ms": 1.0 + (k % 10) * 0.1})
    w.close(summary={"outcome": "success"})
    return path, model_a, model_b, model_c


def _replay(capsys, *args) -> dict:
    assert cli.main(["replay", *map(str, args), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_timeline_and_summary(flown, capsys):
    path, *_ = flown
    r = _replay(capsys, path)
    assert [row["state"] for row in r["timeline"]] == ["PREFLIGHT", "TAKING_OFF", "FLYING", "HOLDING", "FLYING",
                                                      "LANDING", "LANDED"]
    assert r["timeline"][3]["reason"].startswith("video stalled")
    assert r["outcome"] == "success" and r["complete"]
    assert r["flight_duration_s"] == pytest.approx(4.0)  # takeoff command 0.5 s .. landed 4.5 s
    assert r["holding_s"] == pytest.approx(0.2)
    assert r["distance_m"] == pytest.approx(0.075 * 39, abs=1e-6)
    # the box at (0, 0.5) spans y 0.2..0.8; the path runs along y = 0 at height 1 (below its 1.8 m top)
    assert r["min_clearance_m"] == pytest.approx(0.2, abs=1e-6)
    assert r["decisions"] == 40 and r["latency_ms_p50"] == pytest.approx(1.45, abs=0.06)
    assert r["commands"] == {"rc": 40}
    assert r["latency_ms_p50"] <= r["latency_ms_p90"] <= r["latency_ms_p99"] <= r["latency_ms_max"] == 1.9
    assert r["command_rate_hz"] == pytest.approx(1 / 0.033, abs=0.01)  # one rc per frame, 33 ms apart
    assert r["video_gaps"] == [] and r["battery_used_pct"] is None  # no Tello state in this log


def test_text_report(flown, capsys):
    path, *_ = flown
    assert cli.main(["replay", str(path)]) == 0
    out = capsys.readouterr().out
    assert "HOLDING     video stalled" in out and "outcome: success" in out and "min clearance 0.20 m" in out
    # the summary in words, not Python dicts
    assert "{" not in out and "'rc'" not in out
    assert "loop         40 policy decisions at 30.3 Hz; 40 commands sent (40 rc); rc and hover at 30.3 Hz" in out
    assert "goal at (2.00, 0.00, 0.50) m" in out
    assert "latency      frame arrival to rc sent: median 1.4 ms, p90 1.8 ms, p99 1.9 ms, max 1.9 ms" in out
    assert "clearance    0.20 m at the closest approach to a known obstacle" in out
    assert "energy       n/a (no battery readings in the Tello state)" in out
    assert "duration     4.0 s from the takeoff command to landed (the log spans 4.5 s); 0.2 s of it holding" in out


def test_same_model_agrees_fully_on_exact_inputs(flown, capsys):
    path, model_a, _, _ = flown
    a = _replay(capsys, path, "--model", model_a)["agreement"]
    assert a["observations"] == "exact logged inputs" and a["decisions"] == 40
    assert a["forward"] == 1.0 and a["lateral"] == 1.0 and a["both"] == 1.0


def test_a_model_with_another_frame_interval_gets_its_own_stacks(flown, capsys, tmp_path):
    """Same size and depth but frames 0.3 s apart: the logged 0.1 s stacks are not what it would have seen."""
    path, model_a, _, _ = flown
    other = tmp_path / "spaced.onnx"
    other.write_bytes(model_a.read_bytes())
    card = json.loads(model_a.with_suffix(".json").read_text())
    card["frame_interval"] = 0.3
    other.with_suffix(".json").write_text(json.dumps(card))
    a = _replay(capsys, path, "--model", str(other))["agreement"]
    assert a["observations"].startswith("rebuilt from camera JPEGs")


def test_other_model_is_compared_per_head(flown, capsys):
    path, model_a, model_b, model_c = flown
    b = _replay(capsys, path, "--model", model_b)["agreement"]
    assert b["decisions"] == 40 and 0.0 <= b["both"] <= min(b["forward"], b["lateral"]) <= 1.0
    assert b["both"] < 1.0  # a differently initialised network does not copy A on 40 random views
    c = _replay(capsys, path, "--model", model_c)["agreement"]
    assert c["observations"].startswith("rebuilt from camera JPEGs") and c["decisions"] == 40


def test_missing_file_and_bad_model_fail_clearly(flown, tmp_path, capsys):
    path, *_ = flown
    assert cli.main(["replay", str(tmp_path / "none.mcap")]) == 2
    assert "no such file" in capsys.readouterr().err
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"x")
    assert cli.main(["replay", str(path), "--model", str(bad)]) == 2
    assert "bad.json" in capsys.readouterr().err


def test_cut_short_log_is_reported(flown, tmp_path, capsys):
    path, *_ = flown
    blob = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(blob[: len(blob) // 2])
    r = _replay(capsys, cut)
    assert not r["complete"] and r["cut_short"]
    assert math.isfinite(r["log_duration_s"])


def test_stacked_goal_features_take_the_newest_logged_decision_at_or_before_each_time():
    from tello_npe.flight.replay import stacked_goal_features

    times = np.array([0, 100, 200, 300, 400], dtype=np.int64)
    rows = [(1.0, 0.0), (2.0, 0.1), (3.0, 0.2), (4.0, 0.3), (5.0, 0.4)]
    got = stacked_goal_features(times, rows, 350, (6.0, 0.5), depth=3, interval_ns=150, scale=10.0)
    # slots at 50 (-> the decision at 0), 200 (-> at 200, exactly), and the decision itself
    want = np.concatenate([goal_features(1.0, 0.0, 10.0), goal_features(3.0, 0.2, 10.0), goal_features(6.0, 0.5, 10.0)])
    np.testing.assert_allclose(got, want)
    # older than the log: the first decision fills the slot, as the flight's stack fills at its start
    early = stacked_goal_features(times, rows, 20, (1.5, 0.0), depth=2, interval_ns=1000, scale=10.0)
    np.testing.assert_allclose(early, np.concatenate([goal_features(1.0, 0.0, 10.0), goal_features(1.5, 0.0, 10.0)]))
    assert stacked_goal_features(times, rows, 350, (6.0, 0.5), 1, 150, 10.0).tolist() == \
        pytest.approx(goal_features(6.0, 0.5, 10.0).tolist())


def test_a_model_that_stacks_goal_vectors_is_replayed_with_them(flown, capsys, tmp_path):
    """A goal-stacking model (card goal_features.stack 4) is fed the logged goal vectors at its frames' times:
    its agreement is what it picks on exactly those inputs, counted here by hand."""
    from tello_npe.flight.replay import stacked_goal_features
    from tello_npe.flight.log import read_flight_log
    from tello_npe.flight import log as flog

    path, _, _, _ = flown
    torch.manual_seed(5)
    cfg = NetworkConfig(image_size=64, frame_stack=4, goal_dim=8)
    run = tmp_path / "runs" / "d"
    run.mkdir(parents=True)
    torch.save(QNetwork(cfg).eval().state_dict(), run / "policy.pt")
    (run / "run.json").write_text(json.dumps({
        "method": "npe", "arena": "lab", "seed": 5, "command": "test", "settings": {}, "network": cfg.to_dict(),
        "env": {"action_levels": [-1.0, -0.5, 0.0, 0.5, 1.0], "max_speed": 1.0, "step_seconds": 0.1,
                "max_steps": 200, "goal_features": {"distance_scale": 10.0, "stack": 4}}, "progress": {}}))
    model_d, _ = export_mod.export(run, tmp_path / "d.onnx")
    policy = Policy(model_d)
    assert policy.goal_stack == 4
    data = read_flight_log(path)
    recs = [m.data for m in data.topic(flog.POLICY)]
    raw = {flog.stamp_ns(m.data): m.data for m in data.topic(flog.OBSERVATION)}
    times = np.array([r["frame_ns"] for r in recs], dtype=np.int64)
    rows = [(r["distance"], r["bearing"]) for r in recs]
    same = 0
    for r in recs:
        image = np.concatenate([flog.decode_raw(raw[int(s)]) for s in r["stack_ns"]], axis=0)
        goal = stacked_goal_features(times, rows, r["frame_ns"], (r["distance"], r["bearing"]), 4, int(0.1e9), 10.0)
        assert goal.shape == (8,)
        act = policy.act(image, goal)
        same += [act.forward, act.lateral] == r["action"]
    a = _replay(capsys, path, "--model", model_d)["agreement"]
    assert a["observations"] == "exact logged inputs" and a["decisions"] == 40
    assert a["both"] == round(same / 40, 4)
