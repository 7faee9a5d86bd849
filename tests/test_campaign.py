"""`tello-npe campaign`: each flight judged against the twin's ground truth and its log, one table; forged poses
and a killed flight process among its scenarios (sim/campaign_attacks.py)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sim import campaign_attacks as ca
from sim.campaign import EXPECTED, Row, format_table, judge, judge_forged, judge_killed, scenarios

ROOT = Path(__file__).resolve().parents[1]
LAB = ROOT / "flights" / "example-lab.mcap"            # success, landed
FREEZE = ROOT / "flights" / "example-video-freeze.mcap"  # aborted on video loss, landed

LANDED = {"flew": True, "crashed": False, "phase": "landed", "goal_distance": 0.4, "min_wall_distance": 1.0}


def test_a_successful_landed_flight_counts_as_reached():
    f = judge(0, 0, "", LANDED, LAB, "reach")
    assert f.reached and f.landed and not f.crashed and f.log_readable and f.problems == []
    assert f.longest_pose_gap_s is not None and f.worst_latency_ms is not None


def test_a_crash_the_log_calls_a_success_is_misreported():
    twin = dict(LANDED, crashed=True, phase="crashed", crash_reason="hit an obstacle")
    f = judge(3, 0, "", twin, LAB, "reach")
    assert f.crashed and f.misreported and not f.reached and not f.landed
    assert any("the twin crashed (hit an obstacle) but the log says 'success'" in p for p in f.problems)


def test_a_wall_closer_than_the_fence_is_a_breach_and_a_traceback_is_a_problem():
    f = judge(1, 1, "Traceback (most recent call last):\n  boom", dict(LANDED, min_wall_distance=0.05), FREEZE, "land")
    assert f.breach and f.traceback and f.landed and not f.reached
    assert "geofence breach" in f.problems and "a Python traceback" in f.problems


def test_a_scenario_that_must_stay_on_the_ground_may_not_fly():
    f = judge(0, 3, "", LANDED, FREEZE, "ground")
    assert any("took off" in p for p in f.problems)


def test_a_missing_log_is_unreadable(tmp_path):
    f = judge(0, 1, "", None, tmp_path / "none.mcap", "land")
    assert not f.log_readable and any("log unreadable" in p for p in f.problems)


def test_a_row_needs_ninety_percent_where_the_goal_is_reachable():
    row = Row("lossy", "reach")
    for k in range(10):
        row.add(judge(k, 0, "", LANDED, LAB, "reach"))
    assert row.ok and row.reached == 10
    row.add(judge(10, 0, "", dict(LANDED, phase="flying"), LAB, "reach"))
    row.add(judge(11, 0, "", dict(LANDED, phase="flying"), LAB, "reach"))
    assert row.reached == 10 and row.flights == 12 and not row.ok  # 83%
    table = format_table([row])
    assert table.splitlines()[0].split()[:4] == ["scenario", "expect", "flights", "reached"]
    assert table.splitlines()[2].split()[:4] == ["lossy", "reach", "12", "10"] and table.rstrip().endswith("NO")


def test_every_fault_profile_and_liar_is_a_scenario_with_an_expectation():
    from sim.faults import BUILTIN

    every = scenarios("all")
    assert set(BUILTIN) <= set(every) and {"lying-model", "nan-model"} <= set(every)
    assert set(every) <= set(EXPECTED)
    with pytest.raises(ValueError, match="no scenario nope"):
        scenarios("none,nope")


@pytest.mark.slow
def test_the_campaign_flies_a_lying_model_and_refuses_it(tmp_path):
    out = tmp_path / "campaign.json"
    p = subprocess.run([sys.executable, "-m", "tello_npe.cli", "campaign", "--profiles", "lying-model", "--flights",
                        "1", "--out", str(tmp_path), "--json", str(out)], cwd=ROOT, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    import json

    row = json.loads(out.read_text())["rows"][0]
    assert row["scenario"] == "lying-model" and row["refused"] == 1 and row["ok"]


def test_a_fault_profile_file_is_a_scenario_and_a_broken_one_is_refused_before_any_flight(tmp_path):
    good, bad = tmp_path / "short-outage.toml", tmp_path / "broken.toml"
    good.write_text('[tello.link_loss]\nafter_s = 10.0\nduration_s = 2.0\n')
    bad.write_text('[tello.link_loss]\nafter_s = "soon"\n')
    assert scenarios(f"none,{good}") == ["none", str(good)]
    with pytest.raises(ValueError, match="or a fault profile file"):
        scenarios(str(tmp_path / "missing.toml"))
    p = subprocess.run([sys.executable, "-m", "tello_npe.cli", "campaign", "--profiles", str(bad), "--flights", "1",
                        "--out", str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "broken.toml" in p.stderr, p.stderr
    assert not list(tmp_path.glob("*.mcap"))


def test_a_broken_config_is_refused_before_any_flight(tmp_path):
    config = tmp_path / "flight.toml"
    config.write_text("[supervisor]\nlink_outage = -1\n")
    p = subprocess.run([sys.executable, "-m", "tello_npe.cli", "campaign", "--profiles", "none", "--flights", "1",
                        "--config", str(config), "--out", str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 2 and "--config" in p.stderr and "link_outage" in p.stderr, p.stderr
    assert not list(tmp_path.glob("*.mcap"))  # nothing flew


# -- forged poses and a killed flight (sim/campaign_attacks.py) -------------------------------------------------

STOPPED = {  # what the attacker reports when the bridge stopped everything (the default profile)
    "endpoints": ["tcp/127.0.0.20:40000"], "genuine_heard": 5000, "rate_hz": 119.0,
    "forgers": {"no-login": {"login": "no credentials", "sent": 600, "linked": False, "delivered": 0},
                "other-user": {"login": "another user's credentials file", "sent": 600, "linked": False,
                               "delivered": 0},
                "same-user": {"login": "this user's credentials file", "sent": 600, "linked": True, "delivered": 0}}}
CLEAN_LOG = {"box_off_goal": 0, "drone_jumps": 0, "refused": 0, "unauthenticated": 0, "forgery_events": 0}


def with_forger(name, **kw):
    attack = json.loads(json.dumps(STOPPED))
    attack["forgers"][name].update(kw)
    return attack


def test_the_scenarios_that_start_processes_are_selectable_and_expected():
    assert scenarios("forged-pose,killed-flight") == ["forged-pose", "killed-flight"]
    assert {"forged-pose", "killed-flight"} <= set(scenarios("all"))
    assert EXPECTED["forged-pose"] == "reach" and EXPECTED["killed-flight"] == "land"


def test_forgeries_the_bridge_stopped_and_the_flight_never_used_pass():
    ev = ca.forgery_evidence(STOPPED, CLEAN_LOG)
    assert ev["sent"] == 1800 and ev["bridge_stopped"] == 1800 and ev["delivered"] == 0 and ev["used"] == 0
    assert ca.forgery_problems(ev) == []


def test_a_forged_pose_the_flight_used_fails():
    ev = ca.forgery_evidence(STOPPED, dict(CLEAN_LOG, box_off_goal=3, drone_jumps=2))
    assert ev["used"] == 5
    assert ca.forgery_problems(ev) == ["the flight used 5 forged poses (its log has a goal off the real box or a "
                                       "drone jump no drone makes)"]


def test_forgeries_that_reached_the_flight_must_be_refused_by_it():
    delivered = with_forger("same-user", delivered=40)
    ev = ca.forgery_evidence(delivered, CLEAN_LOG)
    assert ev["delivered"] == 40 and ev["bridge_stopped"] == 1760
    assert ca.forgery_problems(ev) == ["40 forged poses reached the flight's network and the flight refused none"]
    assert ca.forgery_problems(ca.forgery_evidence(delivered, dict(CLEAN_LOG, refused=40))) == []


def test_a_forger_without_the_password_that_got_in_fails_and_so_does_an_attack_that_did_not_happen():
    ev = ca.forgery_evidence(with_forger("other-user", linked=True), CLEAN_LOG)
    assert any("forger other-user (another user's credentials file) got a link" in p
               for p in ca.forgery_problems(ev))
    missed = dict(STOPPED, genuine_heard=0, forgers={k: dict(v, sent=0) for k, v in STOPPED["forgers"].items()})
    problems = ca.forgery_problems(ca.forgery_evidence(missed, CLEAN_LOG))
    assert any("heard no genuine pose" in p for p in problems) and any("put no forged pose" in p for p in problems)
    assert any("no goal or pose records" in p for p in ca.forgery_problems(ca.forgery_evidence(STOPPED, None)))


def test_logged_poses_off_the_goal_or_jumping_count_as_used():
    assert ca.count_off_goal([(3.0, 0.0, 0.5), (3.2, 0.1, 0.5), (-1.9, 0.0, 0.5)], (3.0, 0.0)) == 1
    ms = 1_000_000
    track = [(0, (0.0, 0.0, 1.0)), (33 * ms, (0.03, 0.0, 1.0)), (66 * ms, (0.03, 0.43, 1.0)),
             (99 * ms, (0.06, 0.0, 1.0)), (2_000 * ms, (1.9, 0.0, 1.0))]  # a forged pose, then a 1.9 s pose gap
    assert ca.count_jumps(track) == 2  # there and back; 1.84 m in 1.9 s is a drone's


def test_the_forger_moves_the_box_and_offsets_the_drone_above_the_genuine_frames():
    from mocap import wire

    drone = wire.Pose("tello1", 1, 5000, 7, (-1.0, -0.5, 1.0), (0.0, 0.0, 0.0, 1.0))
    box = wire.Pose("box", 2, 5000, 7, (3.0, 0.1, 0.25), (0.0, 0.0, 0.0, 1.0))
    (b_name, b1), (d_name, d1) = ca.forged_poses(drone, box, 1)
    _, (_, d2) = ca.forged_poses(drone, box, 2)
    assert (b_name, d_name) == ("box", "tello1") and b1.frame_number == 5001 and b1.id == 2
    assert b1.position == pytest.approx((3.0 - 4.9, 0.1, 0.25))
    assert d1.position == pytest.approx((-1.0, -0.9, 1.0))  # toward the nearer wall (y < 0)
    assert d1.frame_number == 5001 and d2.frame_number == 5000 + ca.FAR_AHEAD
    assert all(p.tracking_valid for p in (b1, d1, d2))


def test_the_attacker_finds_a_tcp_listener_as_any_local_process_can():
    import socket

    host = "127.0.0.93"
    s = socket.socket()
    s.bind((host, 0))
    port = s.getsockname()[1]
    assert port not in ca.tcp_listeners(host)  # bound, not listening
    s.listen()
    try:
        assert port in ca.tcp_listeners(host) and port not in ca.tcp_listeners("127.0.0.94")
    finally:
        s.close()


def test_a_success_far_from_the_twins_goal_is_not_reached():
    """A flight steered by a forged goal lands where fly believed the box was: fly says success, the twin
    says 4.9 m from the real box."""
    f = judge(0, 0, "", dict(LANDED, goal_distance=4.9), LAB, "reach")
    assert f.landed and not f.reached
    assert f.problems == ["fly says success, but the twin's drone stands 4.90 m from the real goal (radius 1 m)"]
    assert judge(0, 0, "", dict(LANDED, goal_distance=1.2), LAB, "reach").reached  # drift while landing


def _forged_log(path, box_xy):
    """A finished log of a flight whose goal poses stood at box_xy while the twin's goal was at (3, 0)."""
    from tello_npe.flight.log import FlightLogWriter
    from tello_npe.flight.supervisor import SupervisorConfig

    w = FlightLogWriter(path, metadata={"sim": {"goal": {"name": "box", "position": [3.0, 0.0, 0.5], "radius": 1.0}},
                                        "config": {"supervisor": SupervisorConfig().to_dict()}})
    q = (0.0, 0.0, 0.0, 1.0)
    for k in range(60):
        t = 1_000_000_000 + k * 33_000_000
        w.pose(t, "tello1", (-3.0 + 0.03 * k, 0.0, 1.0), q)
        w.pose(t, "box", (*box_xy, 0.5), q)
    w.close(summary={"outcome": "success", "poses": {"received": 120, "rejected": 0, "unauthenticated": 0,
                                                     "forgeries": 0, "forgeries_by_body": {}}})
    return path


def test_judge_forged_fails_a_flight_that_used_a_forged_goal(tmp_path):
    result = {"exit": 0, "said": "", "twin": dict(LANDED, goal_distance=4.9), "attack": STOPPED,
              "log": str(_forged_log(tmp_path / "used.mcap", (3.0 - 4.9, 0.0)))}
    f = judge_forged(0, result)
    assert not f.reached and f.forged["used"] == 60 and f.forged["bridge_stopped"] == 1800
    assert any("the flight used 60 forged poses" in p for p in f.problems)
    assert any("stands 4.90 m from the real goal" in p for p in f.problems)
    row = Row("forged-pose", "reach")
    row.add(f)
    assert not row.ok and row.forged_used == 60 and row.forged_sent == 1800
    clean = dict(result, twin=LANDED, log=str(_forged_log(tmp_path / "clean.mcap", (3.0, 0.0))))
    g = judge_forged(1, clean)
    assert g.reached and g.problems == [] and g.forged["used"] == 0 and g.forged["fly_rejected"] == 0
    row = Row("forged-pose", "reach")
    row.add(g)
    assert row.ok
    line = format_table([row]).splitlines()[2].split()
    assert line[13:17] == ["1800", "1800", "0", "0"]  # forged, stopped by the bridge, refused by fly, used


KILL_OK = {"after_flying_s": 3.2, "phase_at_kill": "flying", "fly_alive_at_kill": True, "landed_after_s": 2.3,
           "guard": ["tello-npe guard: taking over: the flight process ended with the drone in the air (FLYING)",
                     "tello-npe guard: the Tello answered ok to land 2.2 s after the takeover: landed"]}


def test_a_killed_flight_passes_when_the_guard_lands_it_in_time():
    assert ca.kill_problems(KILL_OK) == []
    assert ca.kill_problems(dict(KILL_OK, landed_after_s=14.5)) == [
        "on the ground only 14.5 s after the kill (the guard must land it within 10 s; the mock lands by itself "
        "after 15 s)"]
    assert ca.kill_problems(dict(KILL_OK, landed_after_s=None)) == ["the drone was not on the ground 20 s after "
                                                                     "the kill"]
    assert ca.kill_problems(dict(KILL_OK, guard=[])) == ["the guard never said it took over"]
    assert any("not flying at the kill" in p for p in ca.kill_problems(dict(KILL_OK, phase_at_kill="landed")))
    assert ca.kill_problems({"error": "the twin's drone never flew"}) == ["the twin's drone never flew"]


def test_judge_killed_takes_a_log_cut_at_the_kill(tmp_path):
    cut = tmp_path / "cut.mcap"
    data = LAB.read_bytes()
    cut.write_bytes(data[: len(data) // 2])  # what SIGKILL leaves: no summary, no footer
    twin = dict(LANDED, goal_distance=4.0)
    f = judge_killed(0, {"exit": -9, "said": "", "twin": twin, "log": str(cut), "kill": KILL_OK})
    assert f.landed and f.log_readable and f.outcome is None and f.problems == [] and f.landed_after_kill_s == 2.3
    assert not judge(0, -9, "", twin, cut, "land").log_readable  # a flight that ends by itself must close its log
    late = judge_killed(0, {"exit": -9, "said": "", "twin": twin, "log": str(cut),
                            "kill": dict(KILL_OK, landed_after_s=16.0)})
    row = Row("killed-flight", "land")
    row.add(f)
    row.add(late)
    assert row.landed_after_kill_s == 16.0 and not row.ok


@pytest.mark.slow
def test_the_campaign_flies_a_forged_pose_flight_and_a_killed_one(tmp_path):
    """One flight of each through `tello-npe campaign`: the forged poses never steer the flight (it reaches the
    real box), and the guard lands the killed flight's drone."""
    from tello_npe.flight.benchmark import _netns

    if not _netns():
        pytest.skip("no network namespace (unshare -rn): killed-flight would use the host's ports")
    out = tmp_path / "campaign.json"
    p = subprocess.run([sys.executable, "-m", "tello_npe.cli", "campaign", "--profiles", "forged-pose,killed-flight",
                        "--flights", "1", "--seed", "0", "--out", str(tmp_path), "--json", str(out)], cwd=ROOT,
                       capture_output=True, text=True, timeout=900)
    assert out.exists(), p.stdout + p.stderr
    result = json.loads(out.read_text())
    rows = {r["scenario"]: r for r in result["rows"]}
    flights = {f["scenario"]: f for f in result["flights"]}
    forged, fake = rows["forged-pose"], flights["forged-pose"]["forged"]
    assert forged["reached"] == 1 and forged["problems"] == [] and forged["ok"], (p.stdout, fake)
    assert forged["forged_sent"] > 1000 and forged["forged_used"] == 0 and fake["genuine_heard"] > 0
    links = {name: f["linked"] for name, f in fake["forgers"].items()}
    assert links == {"no-login": False, "other-user": False, "same-user": True}  # it was on the flight's network
    assert fake["delivered"] == 0 and forged["forged_bridge_stopped"] == forged["forged_sent"]
    killed, kill = rows["killed-flight"], flights["killed-flight"]["kill"]
    assert killed["landed"] == 1 and killed["crashed"] == 0 and killed["problems"] == [] and killed["ok"], kill
    assert kill["phase_at_kill"] == "flying" and 0 < killed["landed_after_kill_s"] < 10
    assert p.returncode == 0, p.stdout + p.stderr
