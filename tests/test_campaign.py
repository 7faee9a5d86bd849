"""`tello-npe campaign`: each flight judged against the twin's ground truth and its log, one table."""

import subprocess
import sys
from pathlib import Path

import pytest

from sim.campaign import EXPECTED, Row, format_table, judge, scenarios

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
