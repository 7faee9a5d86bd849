"""Independent jobs (a training run, an export, an evaluation cell) as Ray tasks, each a command of its own.

    runner = Runner("runs/compare/jobs", jobs=2)                # a local Ray cluster of 2 CPUs
    runner = Runner("runs/compare/jobs", address="auto")        # or join a running cluster (`ray start --head`)
    results = runner.run([Job("train/a", ["tello-npe", "train", ...]),
                          Job("eval/a", ["tello-npe", "eval", ..., "--json"], after=("train/a",), json_output=True)])

A `Job` is a command line and what it waits for. Each runs as one Ray task that asks for one CPU and starts the
command as a subprocess (`tello-npe` is this interpreter's `python -m tello_npe`, `python` this interpreter), so
each job has a process of its own, as on the command line: its own threads, its own PyBullet, its own djitellopy
ports. Its stdout and stderr go to `STATE/NAME.log` (stdout to `STATE/NAME.out` instead with `json_output`, whose
last JSON document is the job's `output`).

Each job's result is written to `STATE/NAME.json` when it ends: its command, status (`done` or `failed`), exit
code, seconds, host, the output. Running the same jobs again skips every job whose result says `done` for the same
command, whose `outputs` (files it must leave) still exist and none of whose `after` jobs ran again; a failed job is
tried again. A job whose `after` job failed is `blocked` and not started (no result is written for it).

Progress: one line per change of a job's state (skipped, running, done, failed, blocked), and every
`progress_every` seconds, for each running job whose log has grown, its newest line.

The state folder and the jobs' files must be on one file system that the driver and every worker see: on the local
cluster they are; on a cluster of several machines, use a shared folder. Ray is imported only when a job has to
run: a re-run whose jobs are all done starts no cluster.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import socket
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

NAME_PATTERN = re.compile(r"^[A-Za-z0-9_.-]+(/[A-Za-z0-9_.-]+)*$")
"""A job's name: path-like (`train/bc_s0`), letters, digits, `_`, `.`, `-`; it names its files in the state folder."""


class JobError(ValueError):
    """Jobs that cannot run as given (a duplicate name, an unknown `after`, a cycle): one line naming the job."""


@dataclass(frozen=True)
class Job:
    """One command to run as a Ray task."""

    name: str
    """unique among the jobs of a run; names the job's files in the state folder (`NAME.json`, `NAME.log`)"""
    command: tuple[str, ...]
    """the command line; a first word `tello-npe` or `python` is run by the worker's own interpreter"""
    after: tuple[str, ...] = ()
    """names of jobs that must be done before this one starts"""
    outputs: tuple[str, ...] = ()
    """files the job leaves (relative to `cwd`): a done job whose outputs are gone runs again"""
    json_output: bool = False
    """stdout is a JSON document (`--json`): kept apart from the log and parsed into the result's `output`"""
    progress: str | None = None
    """a file (relative to `cwd`) whose newest line shows the job's progress instead of its log's"""
    cwd: str = field(default_factory=os.getcwd)
    """the folder the command runs in (absolute)"""

    def __post_init__(self) -> None:
        object.__setattr__(self, "command", tuple(str(c) for c in self.command))
        object.__setattr__(self, "after", tuple(self.after))
        object.__setattr__(self, "outputs", tuple(str(o) for o in self.outputs))
        object.__setattr__(self, "cwd", str(Path(self.cwd).resolve()))
        if not NAME_PATTERN.match(self.name) or ".." in self.name.split("/"):
            raise JobError(f"job {self.name!r}: a name is path-like, of letters, digits, _ . - (e.g. train/bc_s0)")
        if not self.command:
            raise JobError(f"job {self.name}: no command")


def resolve_command(command: tuple[str, ...] | list[str]) -> list[str]:
    """The argv to start: `tello-npe ...` and `python ...` through this interpreter."""
    argv = list(command)
    if argv[0] == "tello-npe":
        return [sys.executable, "-m", "tello_npe", *argv[1:]]
    if argv[0] in ("python", "python3"):
        return [sys.executable, *argv[1:]]
    return argv


def last_json(text: str):
    """The last JSON document in `text` (a command's stdout may print lines before it), or None."""
    decoder = json.JSONDecoder()
    found, i = None, 0
    while True:
        i = min((p for p in (text.find("{", i), text.find("[", i)) if p >= 0), default=-1)
        if i < 0:
            return found
        try:
            found, end = decoder.raw_decode(text, i)
            i = end
        except json.JSONDecodeError:
            i += 1


def execute(job: dict, log_path: str, out_path: str | None) -> dict:
    """Run one job's command to its end (in a Ray worker, or anywhere): its result, without writing it.

    The command runs in a session of its own; if the task is cancelled (Ctrl-C in the driver), the whole process
    group is ended before the task gives up."""
    started = time.time()
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    argv = resolve_command(job["command"])
    with open(log_path, "w") as log, (open(out_path, "w") if out_path else open(os.devnull, "w")) as out:
        log.write("$ " + shlex.join(job["command"]) + "\n")
        log.flush()
        try:
            proc = subprocess.Popen(argv, cwd=job["cwd"], stdout=out if out_path else log, stderr=log,
                                    stdin=subprocess.DEVNULL, start_new_session=True)
        except OSError as e:
            return _result(job, "failed", None, started, error=f"could not start {argv[0]}: {e}")
        try:
            code = proc.wait()
        except BaseException:  # cancelled: end the command's whole process group, then give up
            _end_group(proc)
            raise
    output, error = None, None
    if out_path:
        text = Path(out_path).read_text()
        output = last_json(text)
        if output is None and code == 0:
            error = f"no JSON document on stdout ({out_path})"
    if code != 0:
        error = _last_line(Path(log_path)) or f"exit {code}"
    missing = [o for o in job["outputs"] if not (Path(job["cwd"]) / o).exists()]
    if code == 0 and missing and error is None:
        error = f"exit 0 but it left no {', '.join(missing)}"
    return _result(job, "done" if error is None else "failed", code, started, output=output, error=error)


def _end_group(proc: subprocess.Popen) -> None:
    import signal

    for sig, wait in ((signal.SIGINT, 10.0), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            continue


def _result(job: dict, status: str, code, started: float, output=None, error: str | None = None) -> dict:
    return {"name": job["name"], "command": list(job["command"]), "cwd": job["cwd"], "status": status,
            "returncode": code, "error": error, "output": output, "started": started, "finished": time.time(),
            "seconds": round(time.time() - started, 2), "host": socket.gethostname()}


def _last_line(path: Path) -> str | None:
    """The newest non-empty line of a file (reads its tail only)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - 4096))
            lines = [ln.strip() for ln in f.read().decode("utf-8", "replace").splitlines() if ln.strip()]
    except OSError:
        return None
    lines = [ln for ln in lines if not ln.startswith("$ ")]  # the command line execute() writes first
    return lines[-1][:200] if lines else None


def order(jobs: list[Job]) -> list[Job]:
    """The jobs, each after the jobs it waits for; refuses duplicates, unknown `after` names and cycles."""
    by_name: dict[str, Job] = {}
    for j in jobs:
        if j.name in by_name:
            raise JobError(f"job {j.name}: two jobs have this name")
        by_name[j.name] = j
    for j in jobs:
        for a in j.after:
            if a not in by_name:
                raise JobError(f"job {j.name}: waits for {a!r}, which is none of the jobs")
    done, out, visiting = set(), [], set()

    def visit(j: Job, path: tuple[str, ...]) -> None:
        if j.name in done:
            return
        if j.name in visiting:
            raise JobError(f"job {j.name}: waits for itself ({' -> '.join(path + (j.name,))})")
        visiting.add(j.name)
        for a in j.after:
            visit(by_name[a], path + (j.name,))
        visiting.discard(j.name)
        done.add(j.name)
        out.append(j)

    for j in jobs:
        visit(j, ())
    return out


class Runner:
    """Runs jobs as Ray tasks, one CPU each; see the module docstring."""

    def __init__(self, state_dir: str | Path, jobs: int = 2, address: str | None = None,
                 progress_every: float = 30.0, echo=None):
        if jobs < 1:
            raise JobError(f"--jobs {jobs}: at least 1")
        self.state_dir = Path(state_dir).resolve()
        self.jobs = int(jobs)
        self.address = address
        self.progress_every = float(progress_every)
        self.echo = echo or (lambda line: print(line, file=sys.stderr, flush=True))
        self.started_ray = False  # whether the last run() needed a cluster
        self.ran: list[str] = []  # jobs the last run() started

    # -- the files of a job --------------------------------------------------------------------

    def result_path(self, name: str) -> Path:
        return self.state_dir / f"{name}.json"

    def log_path(self, name: str) -> Path:
        return self.state_dir / f"{name}.log"

    def out_path(self, name: str) -> Path:
        return self.state_dir / f"{name}.out"

    def result(self, name: str) -> dict | None:
        """The job's result on disk, or None."""
        try:
            return json.loads(self.result_path(name).read_text())
        except (OSError, json.JSONDecodeError):
            return None

    def _write(self, result: dict) -> None:
        path = self.result_path(result["name"])
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(result, indent=1) + "\n")
        os.replace(tmp, path)

    def _still_done(self, job: Job) -> str | None:
        """Why a job must run although a result exists (None: it is done)."""
        r = self.result(job.name)
        if r is None:
            return "no result yet"
        if r.get("status") != "done":
            return f"it {r.get('status')} last time ({r.get('error')})"
        if list(r.get("command", [])) != list(job.command):
            return "its command changed"
        missing = [o for o in job.outputs if not (Path(job.cwd) / o).exists()]
        if missing:
            return f"{', '.join(missing)} is gone"
        return None

    # -- running -------------------------------------------------------------------------------

    def run(self, jobs: list[Job]) -> dict[str, dict]:
        """Run what is not done yet; every job's result (blocked jobs: status `blocked`, not written to disk)."""
        jobs = order(jobs)
        self.state_dir.mkdir(parents=True, exist_ok=True)
        self.started_ray, self.ran = False, []
        results: dict[str, dict] = {}
        pending: list[Job] = []
        reran: set[str] = set()
        for j in jobs:  # in dependency order: a job whose `after` runs again runs again too
            why = self._still_done(j)
            again = [a for a in j.after if a in reran]
            if why is None and not again:
                results[j.name] = self.result(j.name)
                self.echo(f"[{j.name}] skipped: done before ({results[j.name]['seconds']:.0f} s)")
                continue
            reran.add(j.name)
            pending.append(j)
        if pending:
            self._run_pending(pending, results)
        return {j.name: results[j.name] for j in jobs}

    def _connect(self) -> None:
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no usage report (and no network to send it)
        import ray

        if ray.is_initialized():
            return
        kwargs = dict(include_dashboard=False, log_to_driver=False, configure_logging=True, logging_level="warning")
        if self.address:
            ray.init(address=self.address, **kwargs)
        else:
            ray.init(num_cpus=self.jobs, **kwargs)
        self.started_ray = True

    def _run_pending(self, pending: list[Job], results: dict[str, dict]) -> None:
        import ray

        self._connect()
        try:
            limit = self.jobs
            if self.address:  # the cluster's CPUs bound how many run at once
                limit = max(self.jobs, int(ray.cluster_resources().get("CPU", self.jobs)))
            task = ray.remote(num_cpus=1, max_retries=0)(execute)
            waiting = list(pending)
            running: dict = {}  # ObjectRef -> (job, started, last line shown)
            last_progress = time.monotonic()
            try:
                while waiting or running:
                    for j in list(waiting):
                        if len(running) >= limit:
                            break
                        failed = [a for a in j.after if results.get(a, {}).get("status") in ("failed", "blocked")]
                        if failed:
                            waiting.remove(j)
                            results[j.name] = {"name": j.name, "command": list(j.command), "status": "blocked",
                                               "error": f"{failed[0]} {results[failed[0]]['status']}"}
                            self.echo(f"[{j.name}] blocked: {failed[0]} {results[failed[0]]['status']}")
                            continue
                        if any(results.get(a, {}).get("status") != "done" for a in j.after):
                            continue
                        waiting.remove(j)
                        ref = task.remote(asdict(j), str(self.log_path(j.name)),
                                          str(self.out_path(j.name)) if j.json_output else None)
                        running[ref] = [j, time.monotonic(), None]
                        self.ran.append(j.name)
                        self.echo(f"[{j.name}] running: {shlex.join(j.command)}")
                    if not running:
                        continue
                    ready, _ = ray.wait(list(running), num_returns=1, timeout=1.0)
                    for ref in ready:
                        j, t0, _ = running.pop(ref)
                        try:
                            result = ray.get(ref)
                        except Exception as e:  # the task itself died (worker lost, out of memory)
                            result = _result(asdict(j), "failed", None, time.time() - (time.monotonic() - t0),
                                             error=f"Ray task failed: {type(e).__name__}: {str(e).splitlines()[0]}")
                        self._write(result)
                        results[j.name] = result
                        if result["status"] == "done":
                            self.echo(f"[{j.name}] done in {result['seconds']:.0f} s")
                        else:
                            self.echo(f"[{j.name}] failed in {result['seconds']:.0f} s: {result['error']} "
                                      f"(log: {self.log_path(j.name)})")
                    if time.monotonic() - last_progress >= self.progress_every:
                        last_progress = time.monotonic()
                        for entry in running.values():
                            j, t0, shown = entry
                            source = Path(j.cwd) / j.progress if j.progress else self.log_path(j.name)
                            line = _last_line(source)
                            if line and line != shown:
                                entry[2] = line
                                self.echo(f"[{j.name}] {(time.monotonic() - t0) / 60:.1f} min: {line}")
            except KeyboardInterrupt:
                for ref in running:
                    ray.cancel(ref)  # the task ends its command's process group (execute)
                for ref in running:
                    try:
                        ray.get(ref, timeout=30)
                    except Exception:
                        pass
                raise
        finally:
            if self.started_ray:
                ray.shutdown()


def summary_line(results: dict[str, dict]) -> str:
    """'N done, N failed, N blocked (M skipped)'-style count of a run's results."""
    counts: dict[str, int] = {}
    for r in results.values():
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    return ", ".join(f"{n} {status}" for status, n in sorted(counts.items())) or "no jobs"
