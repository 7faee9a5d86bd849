"""The robustness suite: its cells, its verdicts, and a small run through the real evaluation."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sim.randomize import NOMINAL, STRESS
from tello_npe.arena import load_arena
from tello_npe.learn import suite

MODEL = Path(__file__).resolve().parents[1] / "models" / "npe.onnx"


def test_cells_cover_the_issue_and_load():
    cells = suite.robustness_cells()
    groups = {c.group for c in cells}
    assert groups == {"home", "held-out", "perturbation", "everything"}
    assert {c.name for c in cells if c.group == "held-out"} == {"lounge", "office", "storeroom", "warehouse"}
    names = " ".join(c.name for c in cells if c.group == "perturbation")
    for edge in ("pitch -15", "pitch +5", "fov 60", "fov 85", "latency 0.3", "x0.5", "x1.5", "dim", "bright",
                 "vivid"):
        assert edge in names
    for c in cells:
        load_arena(c.arena)
    pitch = next(c for c in cells if c.name.startswith("pitch -15"))
    assert pitch.world == NOMINAL.fixed(pitch_deg=-15.0)
    assert all(c.world == STRESS for c in cells if c.group == "everything")


@pytest.mark.parametrize("group, policy, teacher, met", [
    ("held-out", 0.64, 0.70, True),    # 90% of a 70% teacher is 63%
    ("held-out", 0.62, 0.70, False),
    ("perturbation", 0.87, 0.96, True),  # where the teacher reaches 95%: 85% and 90% of it (86.4%)
    ("perturbation", 0.86, 0.96, False),
    ("everything", 0.80, 0.99, True),
    ("everything", 0.79, 0.10, False),
])
def test_verdicts(group, policy, teacher, met):
    assert suite.verdict(group, policy, teacher)["met"] is met


def test_home_cells_have_no_suite_target():
    assert suite.verdict("home", 0.5, 1.0)["met"] is None


def test_a_small_suite_runs_policy_and_teacher_on_the_same_worlds(tmp_path):
    cells = [c for c in suite.robustness_cells() if c.name in ("lab", "pitch -15 deg, lab")]
    rows = suite.run_suite(str(MODEL.with_name("npe_nominal.onnx")), cells, episodes=2, seed=3, jobs=1,
                           progress=lambda line: None)
    assert [r["cell"] for r in rows] == ["lab", "pitch -15 deg, lab"]
    for r in rows:
        assert r["policy"]["episodes"] == 2 and r["teacher"]["episodes"] == 2
        assert r["world"]["pitch_deg"] == ([-15.0, -15.0] if "pitch" in r["cell"] else [0.0, 0.0])
    table = suite.format_suite(rows)
    assert "pitch -15 deg, lab" in table and "targets met in" in table
    suite.heat_map(rows, tmp_path / "suite.png", "test")
    assert (tmp_path / "suite.png").stat().st_size > 2000


def test_eval_json_is_strict(tmp_path):
    """NaN (no successful episode has a path length) is written as null."""
    out = subprocess.run([sys.executable, "-m", "tello_npe", "eval", "--model", str(MODEL), "--arena", "lab",
                          "--episodes", "1", "--world", "stress", "--seed", "4", "--json"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    text = out.stdout[out.stdout.index("{"):]
    json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))


@pytest.mark.parametrize("case", ["not a model", "missing arena", "missing camera", "memory of the routed teacher",
                                  "memory without a view"])
def test_eval_refuses_a_users_mistake_in_one_line(tmp_path, case):
    bad = tmp_path / "bad.onnx"
    bad.write_text("hello")
    args = {"not a model": ["--model", str(bad), "--arena", "lab"],
            "missing arena": ["--model", str(MODEL.with_name("npe_nominal.onnx")), "--arena", "nosuch"],
            "missing camera": ["--model", str(MODEL.with_name("npe_nominal.onnx")), "--camera",
                               str(tmp_path / "camera.toml")],
            "memory of the routed teacher": ["--method", "apf", "--teacher", "routed", "--teacher-view-deg", "35",
                                             "--teacher-memory"],
            "memory without a view": ["--method", "apf", "--teacher-memory"]}[case]
    out = subprocess.run([sys.executable, "-m", "tello_npe", "eval", "--episodes", "1", *args],
                         capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.strip().splitlines()[-1].startswith("tello-npe eval: error: ")


def test_eval_puts_boxes_in_the_way_for_the_routed_teacher_and_refuses_too_many():
    out = subprocess.run([sys.executable, "-m", "tello_npe", "eval", "--method", "apf", "--teacher", "routed",
                          "--teacher-escape", "drone", "--arena", "lab", "--episodes", "2", "--surprise", "2", "--json"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    lab = json.loads(out.stdout[out.stdout.index("{"):])["lab"]
    assert lab["surprise"] == 2 and lab["episodes"] == 2 and lab["success_rate"] == 1.0
    out = subprocess.run([sys.executable, "-m", "tello_npe", "eval", "--method", "apf", "--surprise", "9"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and out.stderr.strip() == "tello-npe eval: error: --surprise 9: 0 to 5 boxes"


def test_eval_supervised_flies_through_the_flights_supervisor():
    """`--supervised`: the supervisor's keep-out and held-command check slow the teacher near the lab's boxes (the
    JSON says on what share of the steps); without it nothing changes its commands."""
    fractions = {}
    for flag in ([], ["--supervised"]):
        out = subprocess.run([sys.executable, "-m", "tello_npe", "eval", "--method", "apf", "--teacher", "routed",
                              "--teacher-escape", "drone", "--arena", "lab", "--episodes", "2", *flag, "--json"],
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        lab = json.loads(out.stdout[out.stdout.index("{"):])["lab"]
        assert lab["supervised"] == bool(flag) and lab["success_rate"] == 1.0
        fractions[bool(flag)] = lab["kept_out_fraction"]
    assert fractions[False] == 0.0 and fractions[True] > 0.05, fractions


def test_eval_fenced_flies_through_the_geofence_with_no_obstacles_mapped():
    """`--fenced`: the flight's speed caps and held-command fence clamp slow nearly every command in the small lab
    (no keep-out, so a mapped box cannot be what slows it); with --supervised too it is refused in one line."""
    out = subprocess.run([sys.executable, "-m", "tello_npe", "eval", "--method", "apf", "--teacher", "routed",
                          "--teacher-escape", "drone", "--arena", "lab", "--episodes", "2", "--fenced", "--json"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    lab = json.loads(out.stdout[out.stdout.index("{"):])["lab"]
    assert lab["fenced"] is True and lab["supervised"] is False
    assert lab["kept_out_fraction"] > 0.5, lab
    out = subprocess.run([sys.executable, "-m", "tello_npe", "eval", "--method", "apf", "--arena", "lab",
                          "--supervised", "--fenced"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "--supervised and --fenced" in out.stderr.strip().splitlines()[-1]


def test_a_fenced_suite_fences_the_policy_and_not_its_teacher():
    cells = [c for c in suite.robustness_cells() if c.name == "lab"]
    rows = suite.run_suite(str(MODEL.with_name("npe_nominal.onnx")), cells, episodes=2, seed=3, jobs=1,
                           progress=lambda line: None, policy_fenced=True)
    assert rows[0]["policy_fenced"] is True
    assert rows[0]["policy"]["kept_out_fraction"] > 0.5 and rows[0]["teacher"]["kept_out_fraction"] == 0.0


def test_eval_finds_a_project_model_from_any_directory(tmp_path):
    out = subprocess.run([sys.executable, "-m", "tello_npe", "eval", "--model", "models/npe_nominal.onnx",
                          "--arena", "lab", "--episodes", "1"], capture_output=True, text=True, timeout=120,
                         cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert "lab " in out.stdout


def test_teacher_figures_are_lent_between_runs_of_the_same_cells():
    cells = [c for c in suite.robustness_cells() if c.name == "lab"]
    model = str(MODEL.with_name("npe_nominal.onnx"))
    first = suite.run_suite(model, cells, episodes=2, seed=3, jobs=1, progress=lambda line: None)
    seen = []
    flown = lambda: [line for line in seen if line.startswith("[")]  # noqa: E731  (one line per cell flown)
    second = suite.run_suite(model, cells, episodes=2, seed=3, jobs=1, progress=seen.append, teacher_rows=first)
    assert second[0]["teacher"] == first[0]["teacher"] and len(flown()) == 1  # only the policy flew again
    assert "teacher figures lent for 1 of 1 cells" in seen[0]
    suite.run_suite(model, cells, episodes=2, seed=4, jobs=1, progress=seen.append, teacher_rows=first)
    assert len(flown()) == 3  # other layouts: the teacher flies them
    fourth = suite.run_suite(model, cells, episodes=2, seed=3, jobs=1, progress=seen.append, teacher_rows=first,
                             teacher="routed")
    assert len(flown()) == 5 and fourth[0]["teacher_kind"] == "routed"  # another teacher: it flies them


def test_a_row_written_before_a_world_field_existed_still_lends_its_teacher():
    """The fields added to Randomization since a suite JSON was written, at their defaults, draw the same worlds:
    the row matches today's cell. A world that differs in a value does not."""
    cells = [c for c in suite.robustness_cells() if c.name == "lab"]
    teacher = {"success_rate": 0.5}
    row = {"group": "home", "cell": "lab", "episodes": 2, "seed": 3, "teacher_escape": "drone", "teacher_kind": "apf",
           "teacher": teacher, "world": {k: v for k, v in cells[0].world.to_dict().items()
                                         if k not in ("nominal_camera", "narrow_fov_deg", "narrow_fov_probability")}}
    other = {**row, "world": {**row["world"], "latency_s": [0.3, 0.3]}}
    assert suite._world_key(row["world"]) == suite._world_key(cells[0].world.to_dict())
    assert suite._world_key(other["world"]) != suite._world_key(cells[0].world.to_dict())
    assert suite._world_key({**row["world"], "fog": 1.0}) is None  # a field this version does not know
    seen = []
    rows = suite.run_suite(str(MODEL.with_name("npe_nominal.onnx")), cells, episodes=2, seed=3, jobs=1,
                           progress=seen.append, teacher_rows=[other, row])
    assert rows[0]["teacher"] == teacher and [line for line in seen if line.startswith("[")] == [
        f"[1/1] home: lab (policy): success {rows[0]['policy']['success_rate']:.0%}"]
