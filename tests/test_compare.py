"""`tello-npe compare`: its inputs refused by name, and a smoke comparison (two methods, a tiny budget, a few
layouts, two Ray workers) that trains, exports, evaluates and writes the page with its tables and pictures."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from tello_npe import cli
from tello_npe.learn.compare import (ALIASES, METHODS, CompareError, mean_error, mean_spread, parse_methods,
                                     success_margin)

ROOT = Path(__file__).resolve().parents[1]


def _compare(*argv: str, timeout: float = 560) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tello_npe", "compare", *argv], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


# -- inputs ----------------------------------------------------------------------------------------


def test_methods_in_table_order_with_aliases_and_unknown_ones_refused_by_name():
    assert [m.name for m in parse_methods("imitation,apf,imitation")] == ["apf", "imitation"]
    assert [m.name for m in parse_methods("ppo-camera")] == [
        "ppo-camera-simple", "ppo-camera-risk-seeker", "ppo-camera-heuristic"]
    assert [m.name for m in parse_methods("all")] == list(METHODS)
    assert len(ALIASES["ppo"]) == 6 and [m.name for m in parse_methods("npe")] == ["npe-paper", "npe-best"]
    with pytest.raises(CompareError, match=r"--methods: unknown method 'dqn' \(known: apf, apf-routed, bc, imitation"):
        parse_methods("apf,dqn")


def test_every_trained_method_is_a_recipe_that_train_accepts():
    from tello_npe.learn import train

    parser = cli.build_parser("train")
    for m in METHODS.values():
        if m.kind == "apf":
            continue
        args = parser.parse_args(["train", *m.train, "--seed", "0", "--max-minutes", "20", "--out", "x"])
        s = train.settings_from_args(args)
        assert s.method == m.record_method, m.name
        assert s.init_from == "" and s.max_minutes == 20.0, m.name  # all from random weights, the same budget
        for key, value in m.record:
            assert getattr(s, key) == value, (m.name, key)
    best = train.settings_from_args(parser.parse_args(["train", *METHODS["npe-best"].train, "--out", "x"]))
    assert (best.alpha_start, best.alpha_increment, best.alpha_interval, best.alpha_cap) == (0.0, 0.05, 3000, 0.3)


def test_mean_and_spread_over_seeds():
    assert mean_spread([0.5, 0.7, 0.9], "pct") == "70% ± 20"
    assert mean_spread([12.0], "f1") == "12.0"
    assert mean_spread([None, float("nan")], "f2") == "-"


def test_the_error_of_a_mean_is_the_seeds_spread_or_the_binomial_error_whichever_is_larger():
    mean, se = mean_error([0.5, 0.7, 0.9], 100)
    assert mean == pytest.approx(0.7) and se == pytest.approx(0.2 / 3 ** 0.5)  # the seeds' spread dominates
    mean, se = mean_error([0.5, 0.5, 0.5], 100)  # no spread: the binomial error of 300 layouts, p = 151 / 302
    assert mean == 0.5 and se == pytest.approx((0.5 * 0.5 / 300) ** 0.5)
    mean, se = mean_error([0.0], 100)  # one run at 0%: p = 1 / 102, not a zero error
    assert mean == 0.0 and se == pytest.approx(((1 / 102) * (101 / 102) / 100) ** 0.5)
    assert all(map(math.isnan, mean_error([None, float("nan")], 100)))


def test_a_margin_is_ahead_or_behind_only_beyond_twice_the_error_of_the_difference():
    d, bound, verdict = success_margin([0.56, 0.60, 0.52], [0.30, 0.32, 0.28], 100)
    assert d == pytest.approx(0.26) and verdict == "ahead"
    # both errors binomial (p = 169 / 302 and 91 / 302): the seeds' spreads, 0.023 and 0.012, are smaller
    se_a, se_b = ((169 / 302) * (133 / 302) / 300) ** 0.5, ((91 / 302) * (211 / 302) / 300) ** 0.5
    assert bound == pytest.approx(2 * (se_a ** 2 + se_b ** 2) ** 0.5)
    assert success_margin([0.30, 0.32, 0.28], [0.56, 0.60, 0.52], 100)[2] == "behind"
    assert success_margin([0.50, 0.90, 0.10], [0.40, 0.40, 0.40], 100)[2] == "within the error"  # seeds disagree
    assert success_margin([0.5], [], 100)[2] == "not evaluated"


def test_the_page_sets_npe_best_against_every_other_learned_arm_with_its_verdict(tmp_path):
    from tello_npe.learn.compare import make_plan, write_page

    args = cli.build_parser("compare").parse_args([
        "compare", "--methods", "apf,bc,npe-paper,npe-best", "--seeds", "0,1,2", "--episodes", "100",
        "--arenas", "complex,trap", "--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "results.md"),
        "--trajectories", ""])
    plan = make_plan(args)
    rates = {"bc": {"complex": [0.30, 0.32, 0.28], "trap": [0.10, 0.14, 0.12]},
             "npe-paper": {"complex": [0.60, 0.50, 0.55], "trap": [0.12, 0.10, 0.14]},
             "npe-best": {"complex": [0.56, 0.60, 0.52], "trap": [0.30, 0.0, 0.0]}}
    results = {}
    for (method, run, arena), job in plan.eval_jobs.items():
        if method == "apf":
            continue
        seed = int(run.split("_s")[1].split("_")[0])
        results[job] = {"name": job, "status": "done",
                        "output": {arena: {"episodes": 100, "success_rate": rates[method][arena][seed]}}}
    text = write_page(plan, results)[0].read_text()
    section = text.split("## `npe-best` against the other learned methods\n", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("| `")]
    assert rows[0].startswith("| `bc` | 3 | +26 ± ") and rows[0].split(" | ")[2].endswith(": ahead")
    assert rows[0].endswith(": within the error |")  # trap: npe-best's seeds disagree (30, 0, 0%)
    assert rows[1].startswith("| `npe-paper` | 3 | +1 ± ") and rows[1].endswith(": within the error |")
    assert len(rows) == 2  # the teacher is not a learned arm


def test_method_seeds_trains_those_methods_with_their_own_seeds_and_the_page_says_so(tmp_path):
    from tello_npe.learn.compare import make_plan, write_page

    args = cli.build_parser("compare").parse_args([
        "compare", "--methods", "apf,bc,ppo-laser", "--seeds", "0,1,2", "--method-seeds", "ppo-laser=0",
        "--method-seeds", "bc=1,2", "--episodes", "100", "--arenas", "complex", "--runs", str(tmp_path / "runs"),
        "--out", str(tmp_path / "results.md"), "--trajectories", ""])
    plan = make_plan(args)
    trainings = sorted(j.name for j in plan.jobs if j.name.startswith("train/"))
    assert trainings == ["train/bc_s1_20min", "train/bc_s2_20min", "train/ppo-laser-heuristic_s0_20min",
                         "train/ppo-laser-risk-seeker_s0_20min", "train/ppo-laser-simple_s0_20min"]
    assert "--method-seeds ppo-laser=0 --method-seeds bc=1,2" in plan.command
    results = {job: {"name": job, "status": "done", "output": {"complex": {"episodes": 100, "success_rate": 0.3}}}
               for (method, run, arena), job in plan.eval_jobs.items() if method != "apf"}
    text = write_page(plan, results)[0].read_text()
    assert ("seeds 0, 1, 2; `ppo-laser-simple`, `ppo-laser-risk-seeker`, `ppo-laser-heuristic`: seed 0 only; "
            "`bc`: seeds 1, 2 only)") in text


@pytest.mark.parametrize("argv, message", [
    (["--methods", "apf,sac"], "--methods: unknown method 'sac'"),
    (["--methods", "apf,bc", "--method-seeds", "ppo=0"], "--method-seeds ppo=...: ppo-laser-simple is not in --methods"),
    (["--methods", "apf,bc", "--method-seeds", "apf=0"], "--method-seeds apf=...: apf trains no run here (the teacher)"),
    (["--methods", "bc", "--method-seeds", "bc=0,x"], "--method-seeds bc=0,x: --seeds: comma-separated whole numbers"),
    (["--methods", "bc", "--method-seeds", "sac=0"], "--method-seeds: unknown method 'sac'"),
    (["--reuse", "imitation=/nonexistent/run"], "--reuse imitation=/nonexistent/run: no such run folder"),
    (["--methods", "apf", "--reuse", "bc=/tmp"], "--reuse bc=...: bc is not in --methods"),
    (["--arenas", "simple,atlantis"], "--arenas: atlantis: no such arena file"),
    (["--seeds", "0,x"], "--seeds: comma-separated whole numbers"),
    (["--minutes", "0"], "--minutes: a number of minutes > 0"),
    (["--train-args", "--seed 3"], "--train-args: --seed is the comparison's own"),
    (["--trajectories", "lab", "--arenas", "simple"], "--trajectories: 'lab' is not one of --arenas"),
])
def test_bad_input_is_one_line_naming_the_flag(argv, message, capsys):
    assert cli.main(["compare", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tello-npe compare: error: ") and message in err, err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("kind", ["missing", "binary", "broken", "directory"])
def test_a_bad_file_for_arenas_reuse_runs_or_out_is_one_line_naming_it(kind, tmp_path, capsys):
    bad = {"missing": tmp_path / "nothing-here.toml", "binary": tmp_path / "binary.bin",
           "broken": tmp_path / "broken.toml", "directory": tmp_path / "folder"}
    bad["binary"].write_bytes(bytes(range(256)) * 8)
    bad["broken"].write_text("x = [\n")
    bad["directory"].mkdir()
    path = bad[kind]
    for argv in (["--arenas", str(path)], ["--methods", "bc", "--reuse", f"bc={path}"],
                 ["--runs", str(path), "--out", str(tmp_path / "r.md")], ["--out", str(path)]):
        if argv[0] == "--runs" and kind in ("missing", "directory"):
            continue  # a folder that is there or will be made: fine
        if argv[0] == "--reuse" and kind == "directory":
            (path / "run.json").write_bytes(bytes(range(256)))  # a run folder whose record is binary
        code = cli.main(["compare", *argv, "--dry-run"])
        err = capsys.readouterr().err
        assert code == 2 and err.startswith("tello-npe compare: error: ") and str(path) in err, (argv, err)
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1, (argv, err)


def test_a_reused_imitation_run_must_have_learnt_from_the_plain_apf(tmp_path, capsys):
    """A record from before the routed teacher has no teacher key: it learnt from the plain APF."""
    run = tmp_path / "cmp_imitation"
    run.mkdir()
    (run / "policy.pt").write_bytes(b"weights")
    (run / "run.json").write_text(json.dumps({"method": "imitation", "seed": 0, "settings": {}}))
    assert cli.main(["compare", "--methods", "imitation", "--reuse", f"imitation={run}", "--dry-run"]) == 0
    capsys.readouterr()
    (run / "run.json").write_text(json.dumps({"method": "imitation", "seed": 0, "settings": {"teacher": "routed"}}))
    assert cli.main(["compare", "--methods", "imitation", "--reuse", f"imitation={run}", "--dry-run"]) == 2
    assert "that run's teacher is 'routed', imitation has 'apf'" in capsys.readouterr().err


def test_a_reused_run_of_another_method_is_refused(tmp_path, capsys):
    run = tmp_path / "cmp_bc"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"method": "bc", "seed": 0, "settings": {}}))
    assert cli.main(["compare", "--methods", "imitation", "--reuse", f"imitation={run}"]) == 2
    assert f"--reuse imitation={run}: that run's method is 'bc', imitation is 'imitation'" in capsys.readouterr().err
    (run / "run.json").write_text(json.dumps({"method": "ppo", "seed": 0, "settings": {"observation": "laser",
                                                                                        "ppo_reward": "simple"}}))
    assert cli.main(["compare", "--methods", "ppo-camera-simple", "--reuse", f"ppo-camera-simple={run}"]) == 2
    assert "that run's observation is 'laser', ppo-camera-simple has 'camera'" in capsys.readouterr().err


# -- a smoke comparison ----------------------------------------------------------------------------

TINY_TRAINING = "--arena simple --learning-starts 100 --eval-every 2 --eval-episodes 1 --randomization nominal " \
                "--surprise 0"


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_smoke_comparison_trains_evaluates_and_writes_the_page(tmp_path):
    runs, page = tmp_path / "runs", tmp_path / "docs" / "results.md"
    argv = ["--methods", "apf,imitation", "--seeds", "0", "--minutes", "0.1", "--episodes", "2",
            "--arenas", "simple,heldout/office", "--runs", str(runs), "--out", str(page), "--jobs", "2",
            "--train-args", TINY_TRAINING, "--trajectories", "simple,heldout/office", "--trajectory-layouts", "1",
            "--progress-every", "5"]
    p = _compare(*argv)
    assert p.returncode == 0, p.stdout + p.stderr[-3000:]
    assert "jobs: 8 done; 8 ran now, 0 were done before" in p.stdout
    for line in ("[train/imitation_s0_0.1min] running: tello-npe train --teacher apf --init-from '' --seed 0 "
                 "--max-minutes 0.1",
                 "[export/imitation_s0_0.1min] done in", "[eval/apf/heldout-office] done in",
                 "[trajectories/imitation] done in"):
        assert line in p.stderr, p.stderr[-3000:]

    run = runs / "imitation_s0_0.1min"
    record = json.loads((run / "run.json").read_text())
    assert record["method"] == "imitation" and record["settings"]["max_minutes"] == 0.1
    assert (runs / "models" / "imitation_s0_0.1min.onnx").is_file()
    cell = json.loads((runs / "jobs" / "eval" / "imitation_s0_0.1min" / "heldout-office.json").read_text())
    assert cell["status"] == "done" and cell["output"]["heldout/office"]["episodes"] == 2

    text = page.read_text()
    assert text.startswith("# Results: every method on the same layouts")
    assert "Generated by `tello-npe compare --methods apf,imitation --seeds 0 --minutes 0.1 --episodes 2" in text
    assert "**0.1 minutes** of wall clock each" in text and "seeds 0" in text
    assert "2 layouts per arena" in text and "simple 0, heldout/office 0" in text
    assert "| NPE-DRL | 72% (paper, Gazebo) |" in text and "| D3QN | 34% (paper, Gazebo) |" in text
    assert "| D3QN-LfD | 39% (paper, Gazebo) |" in text and "another simulator" in text
    progress = record["progress"]
    training_row = next(line for line in text.splitlines() if line.startswith("| `imitation` | `"))
    assert f"| {progress['episodes']:,} | {progress['env_steps']:,} | {progress['grad_steps']:,} |" in training_row
    assert "barely trained" in training_row  # a smoke run: reported as it is
    for arena in ("simple", "heldout/office"):
        section = text.split(f"### {arena}\n", 1)[1].split("###", 1)[0]
        assert "| method | runs | success | collision | timeout | steps | path m (successes)" in section
        rows = [line for line in section.splitlines() if line.startswith("| `")]
        assert [r.split(" | ")[0] for r in rows] == ["| `apf`", "| `imitation`"]
        assert all(r.split(" | ")[1] == "1" and r.split(" | ")[2].endswith("%") for r in rows), rows
    apf = json.loads((runs / "jobs" / "eval" / "apf" / "simple.json").read_text())["output"]["simple"]
    assert f"| `apf` | 1 | {100 * apf['success_rate']:.0f}% | {100 * apf['collision_rate']:.0f}% |" in text
    assert "![learning curves](results/learning_curves.png)" in text
    assert "![trajectories](results/trajectories.png)" in text
    for png in ("learning_curves.png", "trajectories.png"):
        data = (tmp_path / "docs" / "results" / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000, png
    paths = json.loads((runs / "trajectories" / "imitation.json").read_text())["episodes"]
    assert [(e["arena_name"], e["seed"]) for e in paths] == [("simple", 10_000_000), ("heldout/office", 10_000_000)]
    assert all(len(e["path"]) >= 2 and e["outcome"] in ("success", "collision", "out_of_bounds", "timeout")
               for e in paths)

    # the same command again: every job done before, no cluster, the page written again
    p = _compare(*argv, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "jobs: 8 done; 0 ran now, 8 were done before" in p.stdout
    assert p.stderr.count("skipped: done before") == 8

    # the run reused into another comparison: exported and evaluated, not trained
    other = tmp_path / "other"
    p = _compare("--methods", "imitation", "--reuse", f"imitation={run}", "--episodes", "1", "--arenas", "simple",
                 "--runs", str(other / "runs"), "--out", str(other / "results.md"), "--trajectories", "")
    assert p.returncode == 0, p.stderr[-2000:]
    assert "jobs: 2 done; 2 ran now" in p.stdout and "train/" not in p.stderr
    text = (other / "results.md").read_text()
    assert f"`imitation`: `{run}`" in text and f"reused: {run}" in text
