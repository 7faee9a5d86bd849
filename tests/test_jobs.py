"""The Ray job runner (tello_npe/learn/jobs.py): jobs in order, real commands on a local cluster of two workers,
results on disk, and the re-run that skips what is done."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from tello_npe.learn.jobs import Job, JobError, Runner, last_json, order, resolve_command, summary_line

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "npe.onnx"


# -- without a cluster ---------------------------------------------------------------------------


def test_jobs_come_after_what_they_wait_for_and_bad_graphs_are_refused_by_name():
    a, b, c = Job("a", ["true"]), Job("b", ["true"], after=("c",)), Job("c", ["true"], after=("a",))
    assert [j.name for j in order([b, a, c])] == ["a", "c", "b"]
    with pytest.raises(JobError, match="job a: two jobs have this name"):
        order([a, Job("a", ["false"])])
    with pytest.raises(JobError, match="job b: waits for 'c', which is none of the jobs"):
        order([a, b])
    with pytest.raises(JobError, match="job x: waits for itself"):
        order([Job("x", ["true"], after=("y",)), Job("y", ["true"], after=("x",))])
    with pytest.raises(JobError, match="a name is path-like"):
        Job("../escape", ["true"])
    with pytest.raises(JobError, match="no command"):
        Job("empty", [])


def test_commands_run_through_this_interpreter_and_json_is_found_after_other_lines():
    assert resolve_command(("tello-npe", "eval")) == [sys.executable, "-m", "tello_npe", "eval"]
    assert resolve_command(("python", "-c", "1")) == [sys.executable, "-c", "1"]
    assert resolve_command(("true",)) == ["true"]
    assert last_json('loading...\n{"simple": {"success_rate": 1.0}}\n') == {"simple": {"success_rate": 1.0}}
    assert last_json("[1, 2]\nnoise {not json\n{\"a\": 1}") == {"a": 1}
    assert last_json("no json here") is None


def test_a_result_on_disk_counts_only_for_the_same_command_and_its_outputs(tmp_path):
    runner = Runner(tmp_path / "state")
    job = Job("eval/x", ["python", "-c", "print(1)"], outputs=("made.txt",), cwd=tmp_path)
    assert runner._still_done(job) == "no result yet"
    runner._write({"name": "eval/x", "command": list(job.command), "status": "done", "seconds": 1.0})
    assert runner._still_done(job) == "made.txt is gone"
    (tmp_path / "made.txt").write_text("x")
    assert runner._still_done(job) is None
    changed = Job("eval/x", ["python", "-c", "print(2)"], outputs=("made.txt",), cwd=tmp_path)
    assert runner._still_done(changed) == "its command changed"
    runner._write({"name": "eval/x", "command": list(job.command), "status": "failed", "error": "exit 1",
                   "seconds": 1.0})
    assert runner._still_done(job).startswith("it failed last time")


# -- on a local Ray cluster of two workers --------------------------------------------------------


def _eval(name: str, arena: str, extra=()) -> Job:
    return Job(name, ["tello-npe", "eval", *extra, "--arena", arena, "--episodes", "2", "--seed", "0", "--json"],
               json_output=True, cwd=ROOT)


@pytest.mark.slow
def test_two_real_evaluations_on_two_workers_then_a_rerun_skips_them(tmp_path):
    lines: list[str] = []
    runner = Runner(tmp_path / "jobs", jobs=2, progress_every=1.0, echo=lines.append)
    jobs = [_eval("eval/npe_simple", "simple", ("--model", str(MODEL))),
            _eval("eval/npe_lab", "lab", ("--model", str(MODEL)))]
    broken = Job("eval/missing_model", ["tello-npe", "eval", "--model", str(tmp_path / "nope.onnx"), "--json"],
                 json_output=True, cwd=ROOT)
    after_broken = Job("export/after_missing", ["python", "-c", "print('never')"], after=("eval/missing_model",),
                       cwd=ROOT)
    results = runner.run(jobs + [broken, after_broken])
    assert runner.started_ray
    assert sorted(runner.ran) == ["eval/missing_model", "eval/npe_lab", "eval/npe_simple"]
    for name, arena in (("eval/npe_simple", "simple"), ("eval/npe_lab", "lab")):
        r = results[name]
        assert r["status"] == "done" and r["returncode"] == 0, r
        summary = r["output"][arena]
        assert summary["episodes"] == 2 and 0.0 <= summary["success_rate"] <= 1.0
        assert summary["success_rate"] + summary["collision_rate"] + summary["timeout_rate"] == pytest.approx(1.0)
        on_disk = json.loads((tmp_path / "jobs" / f"{name}.json").read_text())
        assert on_disk["output"] == r["output"]
        assert on_disk["command"] == list(jobs[0 if "simple" in name else 1].command)
        assert (tmp_path / "jobs" / f"{name}.log").read_text().startswith("$ tello-npe eval")
    bad = results["eval/missing_model"]
    assert bad["status"] == "failed" and bad["returncode"] == 2 and "nope.onnx" in bad["error"]
    assert results["export/after_missing"]["status"] == "blocked"
    assert not (tmp_path / "jobs" / "export" / "after_missing.json").exists()  # tried again next time
    assert any(line.startswith("[eval/npe_simple] running: tello-npe eval") for line in lines)
    assert any(line.startswith("[eval/npe_lab] done in") for line in lines)
    assert any(line.startswith("[export/after_missing] blocked: eval/missing_model failed") for line in lines)
    assert summary_line(results) == "1 blocked, 2 done, 1 failed"

    lines.clear()
    again = runner.run(jobs)
    assert not runner.started_ray and runner.ran == []  # nothing to run: no cluster started
    assert {k: v["output"] for k, v in again.items()} == {k: results[k]["output"] for k in again}
    assert lines == [f"[{j.name}] skipped: done before ({results[j.name]['seconds']:.0f} s)" for j in jobs]
