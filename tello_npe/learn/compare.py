"""`tello-npe compare`: every method trained, exported and evaluated on the same layouts; one regenerated page.

    tello-npe compare [--methods all] [--seeds 0,1,2] [--minutes 20] [--episodes 100] [--runs runs/compare]
                      [--out docs/results.md] [--jobs 2 | --address ADDRESS] [--reuse NAME=RUNDIR[,RUNDIR]] ...

What it does, each step a job of `tello_npe.learn.jobs` (a Ray task, one CPU, the project's own command):

1. trains what is missing: one run per method and seed, `tello-npe train <the method's recipe> --seed S
   --max-minutes M --out RUNS/METHOD_sS_Mmin` (`--reuse` takes existing run folders instead);
2. exports each Q-network run: `tello-npe export RUN --out RUNS/models/RUN.onnx --allow-untrained` (a run too
   short to export normally is evaluated as it is, and the page says so);
3. evaluates every method on the same layouts, one job per run and arena: `tello-npe eval --model X --arena A
   --episodes N --seed S_A --json` (a teacher: `tello-npe eval --method apf --teacher apf|routed --teacher-escape
   drone`; PPO runs: `python -m tello_npe.learn.ppo RUN ... --json`);
4. flies the first run of each method on the first few of those layouts again, recording where it went
   (`python -m tello_npe.learn.compare trajectories ...`);
5. writes the page (`--out`, default docs/results.md) and its pictures beside it (docs/results/*.png): the
   budgets and seeds, the paper's own figures as an anchor, a table per arena (mean and spread over seeds), the
   learning curves of the learned methods on one plot, and the trajectories of every method on the same layouts.

Re-running the same command skips every job that is done (its result is in RUNS/jobs/); a changed budget names new
run folders (METHOD_sS_Mmin), so nothing trained is overwritten. The methods (`METHODS`):

- `apf`: the non-expert teacher alone (true obstacle positions); no training, one row. Every learned arm below
  learns from it, except `imitation-routed`.
- `apf-routed`: the routed teacher alone (the same field pulled at a carrot on the shortest path, tello_npe.route;
  the shipped policy's teacher); no training, one row.
- `bc`, `d3qn-lfd`, `npe-paper`: the recipes of docs/training.md's comparison (bc.toml, d3qn_lfd.toml, npe_paper.toml).
- `imitation`, `d3qn`: the shipped recipe from random weights with the plain APF, as imitation and as D3QN
  without the teacher; `imitation-routed`: the shipped recipe from random weights, its routed teacher.
- `npe-best`: NPE-DRL with the best schedule measured here (the guided recipe's: alpha 0 for 3,000 updates, then
  +0.05 every 3,000 up to 0.3), otherwise the shipped recipe from random weights, as npe-paper.
- `ppo-OBS-REWARD`: Stable-Baselines3 PPO (ppo.toml) on the laser or the camera observation, with the seed's
  simple, risk-seeker or heuristic reward. `ppo` names all six.
"""

from __future__ import annotations

import argparse
import csv
import datetime as _dt
import json
import math
import os
import platform
import shlex
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tello_npe.learn.jobs import Job, JobError, Runner, summary_line
from tello_npe.route import TEACHERS


class CompareError(ValueError):
    """Input the comparison cannot run: one line naming the flag and what is wrong."""


@dataclass(frozen=True)
class Method:
    """One arm of the comparison."""

    name: str
    label: str
    kind: str
    """apf (no training), q (a Q-network: trained, exported, evaluated by tello-npe eval) or ppo"""
    train: tuple[str, ...] = ()
    """the flags of `tello-npe train` that make the method (a recipe and its overrides)"""
    record_method: str = ""
    """what the run's run.json says its method is (checked for --reuse)"""
    record: tuple[tuple[str, str], ...] = ()
    """settings the run's run.json must hold too (PPO's observation and reward, the teacher)"""
    teacher: str = "apf"
    """kind apf: which teacher flies (tello_npe.route.TEACHERS)"""


PPO_OBSERVATIONS = ("laser", "camera")
PPO_REWARDS = ("simple", "risk-seeker", "heuristic")

METHODS: dict[str, Method] = {m.name: m for m in [
    Method("apf", "the APF teacher alone (true obstacle positions)", "apf"),
    Method("apf-routed", "the routed APF teacher alone (true obstacle positions; the shipped policy's teacher)", "apf",
           teacher="routed"),
    Method("bc", "behaviour cloning of the teacher's demonstrations (bc.toml)", "q", ("--config", "bc"), "bc"),
    Method("imitation", "the shipped method, DAgger-style imitation of the plain APF, from random weights", "q",
           ("--teacher", "apf", "--init-from", ""), "imitation", (("teacher", "apf"),)),
    Method("imitation-routed", "DAgger-style imitation of the routed APF (the shipped recipe), from random weights",
           "q", ("--teacher", "routed", "--init-from", ""), "imitation", (("teacher", "routed"),)),
    Method("d3qn", "D3QN without the teacher", "q", ("--method", "d3qn", "--init-from", ""), "d3qn"),
    Method("d3qn-lfd", "D3QN-LfD, DQfD-style learning from demonstrations (d3qn_lfd.toml)", "q",
           ("--config", "d3qn_lfd"), "d3qn-lfd"),
    Method("npe-paper", "NPE-DRL with the paper's schedule (alpha 0.1, +0.05 / 500 updates, to 0.9)", "q",
           ("--config", "npe_paper"), "npe"),
    Method("npe-best", "NPE-DRL with the best schedule measured here (alpha 0, +0.05 / 3,000 updates, to 0.3)", "q",
           ("--method", "npe", "--alpha-start", "0", "--alpha-increment", "0.05", "--alpha-interval", "3000",
            "--alpha-cap", "0.3", "--teacher", "apf", "--init-from", ""), "npe", (("teacher", "apf"),)),
    *[Method(f"ppo-{obs}-{reward}", f"Stable-Baselines3 PPO, {obs} observation, {reward} reward", "ppo",
             ("--config", "ppo", *(("--observation", "camera") if obs == "camera" else ()), "--ppo-reward", reward),
             "ppo", (("observation", obs), ("ppo_reward", reward)))
      for obs in PPO_OBSERVATIONS for reward in PPO_REWARDS],
]}
"""Every method the comparison knows, in the order of its tables."""

ALIASES = {
    "all": list(METHODS),
    "npe": ["npe-paper", "npe-best"],
    "ppo": [m for m in METHODS if m.startswith("ppo-")],
    **{f"ppo-{obs}": [f"ppo-{obs}-{r}" for r in PPO_REWARDS] for obs in PPO_OBSERVATIONS},
}
"""Names that stand for several methods in --methods."""

PAPER = {"npe-paper": ("NPE-DRL", 0.72), "d3qn": ("D3QN", 0.34), "d3qn-lfd": ("D3QN-LfD", 0.39)}
"""The paper's success rates in its complex environment (Zhang et al., IEEE TAI 2025; REFERENCE.md §1), against the
method here that stands for each."""

DEFAULT_ARENAS = "simple,complex,lab,trap,heldout/office"
DEFAULT_EVAL_SEEDS = {"trap": 100}
"""The evaluation seed of an arena (`tello-npe eval --seed`): 0, the reporting layouts, except trap at 100 (as
comparison round 1)."""
APF_ESCAPE = "drone"
"""The teacher's escape side: the one the students learn from (the shipped recipe's teacher_escape)."""
EVAL_LIMIT_STEPS = 400  # tello_npe.learn.evaluate.EVAL_MAX_STEPS, without importing the twin here


# -- the plan --------------------------------------------------------------------------------------------


@dataclass
class Run:
    """One training run of a method: trained here, or reused."""

    method: Method
    seed: int | None
    path: Path
    reused: bool
    train_job: str | None = None
    model: Path | None = None
    """the exported ONNX (kind q)"""
    ready_job: str | None = None
    """the job after which the run (or its model) can be evaluated"""

    @property
    def name(self) -> str:
        return self.path.name if not self.reused else f"{self.method.name}_{self.path.name}"


@dataclass
class Plan:
    methods: list[Method]
    seeds: list[int]
    minutes: float
    episodes: int
    arenas: list[str]
    eval_seeds: dict[str, int]
    runs_dir: Path
    out: Path
    trajectory_cells: list[tuple[str, int]]
    trajectory_layouts: int
    train_args: list[str]
    command: str
    runs: dict[str, list[Run]] = field(default_factory=dict)
    jobs: list[Job] = field(default_factory=list)
    eval_jobs: dict[tuple[str, str, str], str] = field(default_factory=dict)
    """(method, run name, arena) -> job name"""
    trajectory_jobs: dict[str, tuple[str, Path]] = field(default_factory=dict)
    """method -> (job name, JSON file)"""
    method_seeds: dict[str, list[int]] = field(default_factory=dict)
    """method -> its training seeds where --method-seeds gives them in place of `seeds`"""

    def seeds_of(self, method: str) -> list[int]:
        return self.method_seeds.get(method, self.seeds)

    @property
    def pictures(self) -> Path:
        """Where the page's pictures go: docs/results.md -> docs/results/."""
        return self.out.with_suffix("")


def expand_method(word: str, flag: str) -> list[str]:
    """The methods a name or an alias (ppo, ppo-laser, ...) stands for; an unknown one is refused under `flag`."""
    names = ALIASES.get(word, [word])
    if any(n not in METHODS for n in names):
        raise CompareError(f"{flag}: unknown method {word!r} (known: {', '.join(METHODS)}; or {', '.join(ALIASES)})")
    return names


def parse_methods(text: str) -> list[Method]:
    names: list[str] = []
    for word in [w.strip() for w in text.split(",") if w.strip()]:
        for name in expand_method(word, "--methods"):
            if name not in names:
                names.append(name)
    if not names:
        raise CompareError("--methods names no method")
    return [METHODS[n] for n in METHODS if n in names]  # the tables' order


def parse_seeds(text: str) -> list[int]:
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise CompareError(f"--seeds: comma-separated whole numbers, got {text!r}") from None
    if not seeds or any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise CompareError(f"--seeds: distinct whole numbers >= 0, got {text!r}")
    return seeds


def parse_pairs(texts: list[str], flag: str) -> list[tuple[str, str]]:
    pairs = []
    for text in texts:
        whole = flag in ("--reuse", "--method-seeds")  # their values are comma-separated lists themselves
        for item in [text] if whole else [t.strip() for t in text.split(",") if t.strip()]:
            key, sep, value = item.partition("=")
            if not sep or not key.strip() or not value.strip():
                raise CompareError(f"{flag}: expected NAME=VALUE, got {item!r}")
            pairs.append((key.strip(), value.strip()))
    return pairs


def check_reused(method: Method, path: Path) -> None:
    """A run folder given to --reuse must be a finished run of that method."""
    record_path = path / "run.json"
    if not path.exists():
        raise CompareError(f"--reuse {method.name}={path}: no such run folder")
    if not path.is_dir():
        raise CompareError(f"--reuse {method.name}={path}: a file, not a run folder")
    if not record_path.is_file():
        raise CompareError(f"--reuse {method.name}={path}: {record_path} not found: not a training run")
    try:
        record = json.loads(record_path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CompareError(f"--reuse {method.name}={path}: {record_path} is not a run record ({e})") from None
    if not isinstance(record, dict):
        raise CompareError(f"--reuse {method.name}={path}: {record_path} is not a run record (no JSON object)")
    if record.get("method") != method.record_method:
        raise CompareError(f"--reuse {method.name}={path}: that run's method is {record.get('method')!r}, "
                           f"{method.name} is {method.record_method!r}")
    from tello_npe.learn.train import ADDED_SETTINGS  # a key a run's record lacks means what the code did then

    for key, value in method.record:
        got = record.get("settings", {}).get(key, ADDED_SETTINGS.get(key))
        if got != value:
            raise CompareError(f"--reuse {method.name}={path}: that run's {key} is {got!r}, {method.name} has "
                               f"{value!r}")
    weights = ("policy.zip",) if method.kind == "ppo" else ("policy.pt", "checkpoint.pt")
    if not any((path / w).is_file() for w in weights):
        raise CompareError(f"--reuse {method.name}={path}: no weights ({' or '.join(weights)}) in it")


def _arena_tag(arena: str) -> str:
    return Path(arena).stem if arena.endswith(".toml") else arena.replace("/", "-")


def make_plan(args: argparse.Namespace) -> Plan:
    """The jobs of a comparison; every input checked first (a CompareError names the flag)."""
    from tello_npe.arena import ArenaError, load_arena

    methods = parse_methods(args.methods)
    seeds = parse_seeds(args.seeds)
    if not args.minutes > 0 or not math.isfinite(args.minutes):
        raise CompareError(f"--minutes: a number of minutes > 0, got {args.minutes!r}")
    if args.episodes < 1:
        raise CompareError(f"--episodes: at least 1 layout per arena, got {args.episodes}")
    if args.jobs < 1:
        raise CompareError(f"--jobs: at least 1, got {args.jobs}")
    arenas = list(dict.fromkeys(a.strip() for a in args.arenas.split(",") if a.strip()))
    if not arenas:
        raise CompareError("--arenas names no arena")
    for a in arenas:
        try:
            load_arena(a)
        except ArenaError as e:
            raise CompareError(f"--arenas: {e}") from None
    eval_seeds = {a: DEFAULT_EVAL_SEEDS.get(a, 0) for a in arenas}
    for arena, value in parse_pairs(args.eval_seeds, "--eval-seeds"):
        if arena not in eval_seeds:
            raise CompareError(f"--eval-seeds: {arena!r} is not one of --arenas ({', '.join(arenas)})")
        try:
            eval_seeds[arena] = int(value)
        except ValueError:
            raise CompareError(f"--eval-seeds {arena}={value}: a whole number") from None
    trajectory_arenas = [a.strip() for a in args.trajectories.split(",") if a.strip()]
    for a in trajectory_arenas:
        if a not in arenas:
            raise CompareError(f"--trajectories: {a!r} is not one of --arenas ({', '.join(arenas)})")
    if trajectory_arenas and not 0 <= args.trajectory_layouts <= args.episodes:
        raise CompareError(f"--trajectory-layouts: 0 .. --episodes ({args.episodes}), got {args.trajectory_layouts}")
    reuse: dict[str, list[Path]] = {}
    chosen = {m.name for m in methods}
    for name, value in parse_pairs(args.reuse, "--reuse"):
        if name not in METHODS:
            raise CompareError(f"--reuse: unknown method {name!r} (known: {', '.join(METHODS)})")
        if name not in chosen:
            raise CompareError(f"--reuse {name}=...: {name} is not in --methods")
        if METHODS[name].kind == "apf":
            raise CompareError(f"--reuse {name}=...: the teacher has no training run")
        for part in [p.strip() for p in value.split(",") if p.strip()]:
            path = Path(part)
            check_reused(METHODS[name], path)
            if path not in reuse.setdefault(name, []):
                reuse[name].append(path)
    method_seeds: dict[str, list[int]] = {}
    for name, value in parse_pairs(args.method_seeds, "--method-seeds"):
        names = expand_method(name, "--method-seeds")
        try:
            chosen_seeds = parse_seeds(value)
        except CompareError as e:
            raise CompareError(f"--method-seeds {name}={value}: {e}") from None
        for n in names:
            if n not in chosen:
                raise CompareError(f"--method-seeds {name}=...: {n} is not in --methods")
            if METHODS[n].kind == "apf" or n in reuse:
                raise CompareError(f"--method-seeds {name}=...: {n} trains no run here "
                                   f"({'the teacher' if METHODS[n].kind == 'apf' else 'its runs are --reuse'})")
            method_seeds[n] = chosen_seeds
    train_args = shlex.split(args.train_args or "")
    for flag in ("--seed", "--max-minutes", "--out", "--config", "--resume"):
        if flag in train_args:
            raise CompareError(f"--train-args: {flag} is the comparison's own (use --seeds, --minutes, --runs)")

    runs_dir, out = Path(args.runs), Path(args.out)
    if runs_dir.exists() and not runs_dir.is_dir():
        raise CompareError(f"--runs {runs_dir}: a file, not a folder")
    if out.suffix != ".md" or out.is_dir():
        raise CompareError(f"--out {out}: the page is a .md file (its pictures go to {out.with_suffix('')}/)")
    plan = Plan(methods, seeds, float(args.minutes), int(args.episodes), arenas, eval_seeds, runs_dir, out,
                [(a, eval_seeds[a]) for a in trajectory_arenas], int(args.trajectory_layouts), train_args,
                command_line(args), method_seeds=method_seeds)
    for m in methods:
        if m.kind == "apf":
            plan.runs[m.name] = []
            for arena in arenas:
                job = f"eval/{m.name}/{_arena_tag(arena)}"
                plan.jobs.append(Job(job, ["tello-npe", "eval", "--method", "apf", "--teacher", m.teacher,
                                           "--teacher-escape", APF_ESCAPE,
                                           "--arena", arena, "--episodes", str(plan.episodes), "--seed",
                                           str(eval_seeds[arena]), "--json"], json_output=True))
                plan.eval_jobs[(m.name, m.name, arena)] = job
            _trajectory_job(plan, m, None)
            continue
        runs: list[Run] = []
        if m.name in reuse:
            runs = [Run(m, _record_seed(p), p, True) for p in reuse[m.name]]
        else:
            for seed in plan.seeds_of(m.name):
                path = runs_dir / f"{m.name}_s{seed}_{plan.minutes:g}min"
                run = Run(m, seed, path, False)
                run.train_job = f"train/{run.name}"
                weights = "policy.zip" if m.kind == "ppo" else "policy.pt"
                plan.jobs.append(Job(run.train_job, ["tello-npe", "train", *m.train, "--seed", str(seed),
                                                     "--max-minutes", f"{plan.minutes:g}", "--out", str(path),
                                                     *train_args],
                                     outputs=(str(path / "run.json"), str(path / weights))))
                runs.append(run)
        for run in runs:
            run.ready_job = run.train_job
            if m.kind == "q":
                run.model = runs_dir / "models" / f"{run.name}.onnx"
                job = f"export/{run.name}"
                plan.jobs.append(Job(job, ["tello-npe", "export", str(run.path), "--out", str(run.model),
                                           "--allow-untrained"], after=tuple(filter(None, [run.train_job])),
                                     outputs=(str(run.model),)))
                run.ready_job = job
            for arena in arenas:
                job = f"eval/{run.name}/{_arena_tag(arena)}"
                where = ["--arena", arena, "--episodes", str(plan.episodes), "--seed", str(eval_seeds[arena]), "--json"]
                command = (["tello-npe", "eval", "--model", str(run.model), *where] if m.kind == "q" else
                           ["python", "-m", "tello_npe.learn.ppo", str(run.path), *where])
                plan.jobs.append(Job(job, command, after=tuple(filter(None, [run.ready_job])), json_output=True))
                plan.eval_jobs[(m.name, run.name, arena)] = job
        plan.runs[m.name] = runs
        if runs:
            _trajectory_job(plan, m, runs[0])
    # the trainings first: they are the long jobs, and the evaluations of the teacher fill the gaps after them
    first = ("train/", "export/", "eval/", "trajectories/")
    plan.jobs.sort(key=lambda j: next(i for i, p in enumerate(first) if j.name.startswith(p)))
    return plan


def command_line(args: argparse.Namespace) -> str:
    """The comparison's command, every setting spelled out (what the page says it was generated by)."""
    words = ["tello-npe", "compare", "--methods", args.methods, "--seeds", args.seeds, "--minutes", f"{args.minutes:g}",
             "--episodes", str(args.episodes), "--arenas", args.arenas]
    for pair in args.eval_seeds:
        words += ["--eval-seeds", pair]
    words += ["--runs", args.runs, "--out", args.out]
    for pair in args.reuse:
        words += ["--reuse", pair]
    for pair in args.method_seeds:
        words += ["--method-seeds", pair]
    words += ["--address", args.address] if args.address else ["--jobs", str(args.jobs)]
    if args.train_args:
        words += ["--train-args", args.train_args]
    words += ["--trajectories", args.trajectories, "--trajectory-layouts", str(args.trajectory_layouts)]
    return " ".join(shlex.quote(w) for w in words)


def _record_seed(path: Path) -> int | None:
    return json.loads((path / "run.json").read_text()).get("seed")


def _trajectory_job(plan: Plan, m: Method, run: Run | None) -> None:
    if not plan.trajectory_cells or not plan.trajectory_layouts:
        return
    out = plan.runs_dir / "trajectories" / f"{m.name}.json"
    source = (["--apf", "--teacher", m.teacher] if m.kind == "apf" else
              ["--model", str(run.model)] if m.kind == "q" else ["--ppo-run", str(run.path)])
    job = f"trajectories/{m.name}"
    cells = ",".join(f"{a}={s}" for a, s in plan.trajectory_cells)
    plan.jobs.append(Job(job, ["python", "-m", "tello_npe.learn.compare", "trajectories", *source, "--cells", cells,
                               "--layouts", str(plan.trajectory_layouts), "--out", str(out)],
                         after=tuple(filter(None, [run.ready_job if run else None])), outputs=(str(out),)))
    plan.trajectory_jobs[m.name] = (job, out)


# -- trajectories: where each method flew ------------------------------------------------------------------


class _Recorder:
    """An environment that records the drone's path: what `run_episodes` steps, with the twin's position kept."""

    def __init__(self, env, inner):
        self.env, self.inner = env, inner  # inner(): the TelloNPEEnv flying now (PPOEnv switches per episode)
        self.episodes: list[dict] = []

    def _twin(self):
        return self.inner().twin

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        tw, arena = self._twin(), self.inner().arena
        layout = tw.layout
        self.episodes.append({
            "arena": arena.name, "seed": kwargs.get("seed"),
            "bounds": [list(map(float, arena.bounds_min[:2])), list(map(float, arena.bounds_max[:2]))],
            "obstacles": [_obstacle_dict(o) for o in layout.obstacles],
            "goal": [float(layout.goal.position[0]), float(layout.goal.position[1])],
            "goal_radius": float(layout.goal.radius), "path": [[float(tw.position[0]), float(tw.position[1])]],
            "outcome": None})
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        p = self._twin().position
        self.episodes[-1]["path"].append([round(float(p[0]), 3), round(float(p[1]), 3)])
        if terminated or truncated:
            self.episodes[-1]["outcome"] = info.get("outcome") or "timeout"
        return obs, reward, terminated, truncated, info

    def close(self):
        self.env.close()


def _obstacle_dict(o) -> dict:
    if o.shape == "cylinder":
        return {"shape": "cylinder", "x": o.x, "y": o.y, "radius": o.radius, "height": o.height}
    return {"shape": "box", "x": o.x, "y": o.y, "size": list(o.size), "yaw": o.yaw, "height": o.height}


def record_trajectories(source: dict, cells: list[tuple[str, int]], layouts: int) -> list[dict]:
    """The first `layouts` evaluation layouts of each (arena, eval seed), flown as `tello-npe eval` flies them;
    `source`: {"apf": True, "teacher": apf|routed} | {"model": ONNX} | {"ppo_run": DIR}."""
    from sim.envs import TelloNPEEnv
    from tello_npe.learn.episodes import eval_seeds, run_episodes

    episodes: list[dict] = []
    for arena, seed in cells:
        seeds = eval_seeds(seed, layouts)
        if source.get("ppo_run"):
            import dataclasses

            import torch

            from tello_npe.learn.ppo import load_run, make_ppo_env, run_ppo_episodes

            torch.set_num_threads(1)
            s, model = load_run(Path(source["ppo_run"]))
            env = make_ppo_env(dataclasses.replace(s, surprise=0), [arena], max_steps=EVAL_LIMIT_STEPS,
                               randomization="nominal")
            rec = _Recorder(env, lambda env=env: env.env)
            try:
                run_ppo_episodes(model, rec, seeds)
            finally:
                rec.close()
        elif source.get("apf"):
            env = TelloNPEEnv(arena=arena, max_steps=EVAL_LIMIT_STEPS, teacher_escape=APF_ESCAPE, frame_stack=1,
                              image_size=64, teacher=source.get("teacher", "apf"))
            rec = _Recorder(env, lambda env=env: env)
            try:
                run_episodes(None, rec, seeds, use_teacher=True)
            finally:
                rec.close()
        else:
            from tello_npe.learn.evaluate import policy_actor, policy_env
            from tello_npe.policy.runtime import Policy

            policy = Policy(source["model"])
            env = policy_env(policy, arena, EVAL_LIMIT_STEPS)
            rec = _Recorder(env, lambda env=env: env)
            try:
                run_episodes(policy_actor(policy, env), rec, seeds)
            finally:
                rec.close()
        for ep in rec.episodes:
            ep["arena_name"] = arena
            ep["eval_seed"] = seed
        episodes += rec.episodes
    return episodes


def trajectories_main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m tello_npe.learn.compare trajectories",
                                description="fly one method on the first evaluation layouts and record its paths")
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--apf", action="store_true", help="a teacher (--teacher)")
    who.add_argument("--model", help="an exported policy (ONNX with its card)")
    who.add_argument("--ppo-run", help="a PPO run folder")
    p.add_argument("--cells", required=True, help="ARENA=EVAL_SEED,... (tello-npe eval --seed of each arena)")
    p.add_argument("--layouts", type=int, default=2, help="the first this many layouts of each")
    p.add_argument("--out", required=True, help="JSON file to write")
    p.add_argument("--teacher", choices=list(TEACHERS), default="apf", help="with --apf: which teacher flies")
    a = p.parse_args(argv)
    cells = [(k, int(v)) for k, v in parse_pairs([a.cells], "--cells")]
    source = {"apf": a.apf, "model": a.model, "ppo_run": a.ppo_run, **({"teacher": a.teacher} if a.apf else {})}
    episodes = record_trajectories(source, cells, a.layouts)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"source": source, "episodes": episodes}) + "\n")
    print(f"wrote {out}: {len(episodes)} episodes")
    return 0


# -- reading what the jobs left --------------------------------------------------------------------------


def _number(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def cell_summary(result: dict | None) -> dict | None:
    """The summary of one evaluation job's output (one arena), or None."""
    if not result or result.get("status") != "done" or not isinstance(result.get("output"), dict):
        return None
    values = list(result["output"].values())
    return values[0] if len(values) == 1 and isinstance(values[0], dict) else None


def read_curves(run: Run) -> dict:
    """A run's learning curve: agent episodes (x: episode, minutes; rolling success) and greedy validation."""
    window = 50
    episodes, minutes, outcomes, v_ep, v_min, v_val = [], [], [], [], [], []
    if run.method.kind == "ppo":
        path = run.path / "ppo.csv"
        rows = list(csv.DictReader(open(path))) if path.exists() else []
        for r in rows:
            s = _number(r.get("success_recent"))
            if math.isfinite(s):
                episodes.append(_number(r["episodes"]))
                minutes.append(_number(r["wall_seconds"]) / 60)
                outcomes.append(s)
            v = _number(r.get("validation_success"))
            if math.isfinite(v):
                v_ep.append(_number(r["episodes"]))
                v_min.append(_number(r["wall_seconds"]) / 60)
                v_val.append(v)
        return {"episodes": episodes, "minutes": minutes, "success": outcomes, "val_episodes": v_ep,
                "val_minutes": v_min, "validation": v_val}
    path = run.path / "curves.csv"
    rows = list(csv.DictReader(open(path))) if path.exists() else []
    flown = []
    for r in rows:
        v = _number(r.get("validation_success"))
        if math.isfinite(v):
            v_ep.append(_number(r["episode"]))
            v_min.append(_number(r["wall_seconds"]) / 60)
            v_val.append(v)
        if r.get("outcome") and r.get("phase", "") != "demo":  # the agent's own episodes (not the teacher's demos)
            flown.append(r)
    ok = np.array([r["outcome"] == "success" for r in flown], dtype=float)
    for i, r in enumerate(flown):
        episodes.append(_number(r["episode"]))
        minutes.append(_number(r["wall_seconds"]) / 60)
        outcomes.append(float(ok[max(0, i - window + 1): i + 1].mean()))
    return {"episodes": episodes, "minutes": minutes, "success": outcomes, "val_episodes": v_ep,
            "val_minutes": v_min, "validation": v_val}


def run_facts(run: Run) -> dict:
    """What the training table says of a run: budget, progress, status, notes."""
    record_path = run.path / "run.json"
    if not record_path.exists():
        return {"missing": True}
    record = json.loads(record_path.read_text())
    s, progress = record.get("settings", {}), record.get("progress", {})
    updates = progress.get("updates") if run.method.kind == "ppo" else progress.get("grad_steps")
    facts = {"seed": record.get("seed"), "budget_minutes": s.get("max_minutes"),
             "minutes": _number(progress.get("wall_seconds")) / 60, "episodes": progress.get("episodes"),
             "env_steps": progress.get("env_steps"), "updates": updates, "status": record.get("status", "?"),
             "best_validation": progress.get("best_validation"), "notes": []}
    if run.method.kind == "ppo":
        facts["rollouts"] = progress.get("iterations")
    curves = read_curves(run)
    success = curves["success"]
    facts["last_success"] = success[-1] if success else math.nan
    facts["trend"] = math.nan
    if len(success) >= 4:  # the rolling success of the run's last quarter against the quarter before it
        q = len(success) // 4
        facts["trend"] = float(np.mean(success[-q:]) - np.mean(success[-2 * q:-q]))
    if run.method.kind == "q" and (updates or 0) < 1000:
        facts["notes"].append(f"barely trained: {updates or 0} updates (export needs 1,000; exported with "
                              "--allow-untrained)")
    if run.method.name == "d3qn-lfd":
        rows = list(csv.DictReader(open(run.path / "curves.csv"))) if (run.path / "curves.csv").exists() else []
        if not any(r.get("phase") == "self-play" for r in rows):
            facts["notes"].append(f"never left pre-training ({updates or 0} of {s.get('lfd_pretrain_updates')} "
                                  "updates): no self-play")
    demos = record.get("demonstrations")
    if demos and run.method.name in ("bc", "d3qn-lfd"):
        wanted = s.get("bc_demo_steps") if run.method.name == "bc" else s.get("lfd_demo_steps")
        if (demos.get("steps") or 0) < (wanted or 0):
            facts["notes"].append(f"demonstrations cut short: {demos.get('steps')} of {wanted} steps, nothing learnt "
                                  "after them")
    if run.reused:
        facts["notes"].append(f"reused: {run.path}")
    return facts


# -- the page --------------------------------------------------------------------------------------------

METRICS = [("success", "success_rate", "pct"), ("collision", "collision_rate", "pct"),
           ("timeout", "timeout_rate", "pct"), ("steps", "mean_steps", "f0"),
           ("path m (successes)", "mean_path_length_success", "f1"),
           ("energy m²/s (successes)", "mean_energy_success", "f1"),
           ("min clearance m (mean of episodes)", "mean_min_clearance", "f2"),
           ("min clearance m (all)", "min_clearance", "f2")]


def _fmt(value: float, kind: str) -> str:
    if value is None or not math.isfinite(value):
        return "-"
    if kind == "pct":
        return f"{100 * value:.0f}%"
    return f"{value:.{kind[1]}f}"


def mean_spread(values: list, kind: str) -> str:
    """'mean ± sd' over seeds (sd of the seeds' values, n - 1), 'value' for one, '-' for none."""
    xs = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    if not xs:
        return "-"
    if len(xs) == 1:
        return _fmt(xs[0], kind)
    m, sd = float(np.mean(xs)), float(np.std(xs, ddof=1))
    if kind == "pct":
        return f"{100 * m:.0f}% ± {100 * sd:.0f}"
    return f"{_fmt(m, kind)} ± {_fmt(sd, kind)}"


def mean_error(rates: list[float], episodes: int) -> tuple[float, float]:
    """A method's mean success over its seeds' runs and the standard error of that mean.

    The error is the larger of the seeds' spread (sd / sqrt(n), n - 1 in the sd; none with one run) and the binomial
    error of the pooled episodes, with p = (successes + 1) / (n E + 2) so that 0% and 100% still carry one.
    """
    xs = [float(r) for r in rates if r is not None and math.isfinite(float(r))]
    if not xs or episodes < 1:
        return math.nan, math.nan
    n, mean = len(xs), float(np.mean(xs))
    spread = float(np.std(xs, ddof=1)) / math.sqrt(n) if n > 1 else 0.0
    p = (mean * n * episodes + 1) / (n * episodes + 2)
    return mean, max(spread, math.sqrt(p * (1 - p) / (n * episodes)))


def success_margin(a: list[float], b: list[float], episodes: int) -> tuple[float, float, str]:
    """(d, bound, verdict) for method A against B on one arena: d the difference of mean success, bound twice the
    standard error of d; 'ahead' when d > bound, 'behind' when d < -bound, else 'within the error'
    (docs/lab-notes/three-seeds-round.md)."""
    mean_a, se_a = mean_error(a, episodes)
    mean_b, se_b = mean_error(b, episodes)
    if not (math.isfinite(mean_a) and math.isfinite(mean_b)):
        return math.nan, math.nan, "not evaluated"
    d, bound = mean_a - mean_b, 2 * math.sqrt(se_a ** 2 + se_b ** 2)
    return d, bound, "ahead" if d > bound else "behind" if d < -bound else "within the error"


MARGIN_REFERENCES = ("npe-best", "npe-paper")
"""The arm the page sets against every other learned one: NPE-DRL with the best schedule, else the paper's."""


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def _git_commit() -> str:
    try:
        p = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10,
                           cwd=Path(__file__).resolve().parents[2])
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, timeout=10, cwd=Path(__file__).resolve().parents[2]).stdout.strip()
        return p.stdout.strip() + (" with uncommitted changes" if dirty else "") if p.returncode == 0 else "?"
    except (OSError, subprocess.SubprocessError):
        return "?"


def _cpu() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "?"


def collect(plan: Plan, results: dict[str, dict]) -> dict:
    """Per method: its runs' facts and, per arena, each run's summary."""
    data: dict[str, dict] = {}
    for m in plan.methods:
        runs = plan.runs.get(m.name, [])
        entry = {"runs": [], "cells": {a: [] for a in plan.arenas}, "missing": []}
        names = [m.name] if m.kind == "apf" else [r.name for r in runs]
        for run in runs:
            entry["runs"].append((run, run_facts(run)))
        for name in names:
            for arena in plan.arenas:
                job = plan.eval_jobs.get((m.name, name, arena))
                summary = cell_summary(results.get(job))
                if summary is None:
                    r = results.get(job) or {}
                    entry["missing"].append(f"{name} on {arena}: {r.get('status', 'not run')}"
                                            + (f" ({r.get('error')})" if r.get("error") else ""))
                else:
                    entry["cells"][arena].append(summary)
        data[m.name] = entry
    return data


def write_page(plan: Plan, results: dict[str, dict], runner: Runner | None = None) -> list[Path]:
    """docs/results.md (plan.out) and its pictures; returns the files written."""
    data = collect(plan, results)
    plan.pictures.mkdir(parents=True, exist_ok=True)
    written = []
    curves_png = plan.pictures / "learning_curves.png"
    if plot_learning_curves(plan, curves_png):
        written.append(curves_png)
    traj_png = plan.pictures / "trajectories.png"
    if plot_trajectories(plan, traj_png):
        written.append(traj_png)
    rel = os.path.relpath(plan.pictures, plan.out.parent)
    learned = [m for m in plan.methods if m.kind != "apf"]
    trained_here = any(not r.reused for m in learned for r in plan.runs.get(m.name, []))
    now = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    L: list[str] = []
    L += ["# Results: every method on the same layouts", "",
          f"Generated by `{plan.command}` on {now}, at commit {_git_commit()}, on {os.cpu_count()} cores "
          f"({_cpu()}). Do not edit: run the command again (`tello-npe compare --help`; what it runs is in "
          "docs/training.md, \"The comparison: `tello-npe compare`\").", ""]
    L += ["## What was run", ""]
    seeds_text = ", ".join(map(str, plan.seeds))
    by_seeds: dict[tuple[int, ...], list[str]] = {}
    for name, chosen_seeds in plan.method_seeds.items():
        by_seeds.setdefault(tuple(chosen_seeds), []).append(f"`{name}`")
    for chosen_seeds, names in by_seeds.items():
        seeds_text += (f"; {', '.join(names)}: seed{'s' if len(chosen_seeds) > 1 else ''} "
                       f"{', '.join(map(str, chosen_seeds))} only")
    L.append(f"- **Methods**: {', '.join(f'`{m.name}`' for m in plan.methods)}.")
    if trained_here:
        L.append(f"- **Training**: one run per method and seed (seeds {seeds_text}), **{plan.minutes:g} minutes** of "
                 "wall clock each (demonstrations and pre-training included), from random weights, each a "
                 "`tello-npe train` of its own with one CPU (a Ray task; the jobs ran "
                 f"{runner.jobs if runner else '?'} at a time). The episodes, environment steps and updates each run "
                 "made in that time are in the training table.")
    if any(r.reused for m in learned for r in plan.runs.get(m.name, [])):
        L.append("- **Reused runs** (`--reuse`, trained before, by their own commands): "
                 + "; ".join(f"`{m.name}`: " + ", ".join(f"`{r.path}`" for r in plan.runs[m.name] if r.reused)
                             for m in learned if any(r.reused for r in plan.runs.get(m.name, []))) + ".")
    if plan.train_args:
        L.append(f"- **Extra training flags** for every run: `{' '.join(plan.train_args)}`.")
    L.append(f"- **Evaluation**: {plan.episodes} layouts per arena, the same for every method "
             f"(`tello-npe eval --seed`: " + ", ".join(f"{a} {plan.eval_seeds[a]}" for a in plan.arenas)
             + f"), {EVAL_LIMIT_STEPS}-step limit, the nominal world (the twin's camera, the arenas' colours jittered per layout), the "
             "final weights (policy.pt / policy.zip). No run trained on these layouts; the held-out families "
             "(`heldout/...`) no run trained in at all.")
    if any(m.kind == "apf" for m in plan.methods):
        L.append(f"- **The teachers** (`apf`: the paper's non-expert field, pulled straight at the goal; `apf-routed`: "
                 "the same field pulled at a carrot 1.5 m down the shortest collision-free path) read the true "
                 f"obstacle positions (never the camera), escape side `{APF_ESCAPE}`; each is deterministic and needs "
                 "no training: one row, no spread. Every learned arm learns from `apf` except `imitation-routed`.")
    L.append("- **Cells**: mean ± standard deviation over the seeds' runs (one value where there is one run); "
             "collision includes leaving the arena; steps over all episodes; path length and energy over the "
             "successful ones (energy: the integral of the squared commanded speed, sim/envs.py); minimum clearance: "
             "the mean of each episode's closest approach to an obstacle, and the closest of all.")
    L.append("")

    L += ["## The paper's figures (another simulator)", "",
          "Zhang et al., NPE-DRL (IEEE TAI 2025), success in *their* complex environment: Gazebo with "
          "hector_quadrotor, 10 cylinders, 224 px images, their budgets. **Not this twin, not these layouts, not "
          "these budgets**: an anchor, not a comparison.", ""]
    rows = []
    for key, (name, rate) in PAPER.items():
        ours = "-"
        if key in data:
            cell = [c.get("success_rate") for c in data[key]["cells"].get("complex", [])]
            ours = mean_spread(cell, "pct") if "complex" in plan.arenas else "(complex not evaluated)"
        else:
            ours = "(not in this comparison)"
        rows.append([name, f"{100 * rate:.0f}% (paper, Gazebo)", f"`{key}`", ours])
    L += [_table(["method", "the paper's complex scene", "here", "here: complex"], rows), ""]

    if learned:
        L += ["## Training", "",
              "Each run as its run.json says at its end. *Training success* is the mean over the last 50 episodes the "
              "agent flew in training (the teacher's actions included where the method lets it act: imitation and "
              "npe, over their first 30,000 steps; bc and d3qn-lfd's demonstrations left out); *trend* is the last "
              "quarter of the run's rolling training success less the quarter before it (positive: still rising "
              "when the budget ended). No run is called converged here: every one stopped at its budget.", ""]
        rows = []
        for m in learned:
            for run, f in data[m.name]["runs"]:
                if f.get("missing"):
                    rows.append([f"`{m.name}`", f"`{run.path}`", str(run.seed), "-", "-", "-", "-", "-",
                                 "not trained (no run.json)", "-", "-", "-", ""])
                    continue
                rows.append([f"`{m.name}`", f"`{run.path}`", str(f["seed"]), _g(f["budget_minutes"]),
                             _fmt(f["minutes"], "f1"), _int(f["episodes"]), _int(f["env_steps"]),
                             _int(f["updates"]) + (f" ({_int(f['rollouts'])} rollouts)" if f.get("rollouts") else ""),
                             f["status"], _fmt(f["last_success"], "pct"),
                             _signed(f["trend"]), _fmt(_number(f["best_validation"]), "pct")
                             if _number(f["best_validation"]) >= 0 else "-", "; ".join(f["notes"])])
        L += [_table(["method", "run", "seed", "budget min", "wall min", "episodes", "env steps", "updates", "status",
                      "training success", "trend", "best validation", "notes"], rows), ""]

    L += ["## Results per arena", ""]
    for arena in plan.arenas:
        L += [f"### {arena}", "",
              f"{plan.episodes} layouts, `tello-npe eval --seed {plan.eval_seeds[arena]}`, {EVAL_LIMIT_STEPS}-step "
              "limit.", ""]
        rows = []
        for m in plan.methods:
            cells = data[m.name]["cells"][arena]
            n_runs = len(cells)
            row = [f"`{m.name}`", str(n_runs)]
            row += [mean_spread([c.get(k) for c in cells], kind) for _, k, kind in METRICS]
            if not cells:
                row = [f"`{m.name}`", "0"] + ["not evaluated"] + ["-"] * (len(METRICS) - 1)
            rows.append(row)
        L += [_table(["method", "runs", *[h for h, _, _ in METRICS]], rows), ""]
    never = [m.name for m in learned if any(data[m.name]["cells"].values()) and all(
        c.get("success_rate") == 0 for cells in data[m.name]["cells"].values() for c in cells)]
    if never:
        L += [f"Never reached the goal on any layout of any arena: {', '.join(f'`{n}`' for n in never)}.", ""]
    L += ["Methods: " + "; ".join(f"`{m.name}`: {m.label}" for m in plan.methods) + ".", ""]

    reference = next((m for name in MARGIN_REFERENCES for m in learned
                      if m.name == name and any(data[m.name]["cells"].values())), None)
    others = [m for m in learned if m is not reference] if reference is not None else []
    if others:
        ref_rates = {a: [c.get("success_rate") for c in data[reference.name]["cells"][a]] for a in plan.arenas}
        L += [f"## `{reference.name}` against the other learned methods", "",
              f"Success of `{reference.name}` less the other method's (means over their runs, percentage points), "
              "± twice the standard error of that difference; *ahead* or *behind* where the difference is beyond "
              "it. A method's error is the larger of its seeds' spread (sd / sqrt(runs)) and the binomial error of "
              "its pooled layouts (docs/lab-notes/three-seeds-round.md); with one run there is no spread to read.", ""]
        rows = []
        for m in others:
            row = [f"`{m.name}`", str(len(data[m.name]["cells"][plan.arenas[0]]))]
            for arena in plan.arenas:
                d, bound, verdict = success_margin(ref_rates[arena], [c.get("success_rate") for c in
                                                                      data[m.name]["cells"][arena]], plan.episodes)
                row.append(verdict if not math.isfinite(d) else f"{100 * d:+.0f} ± {100 * bound:.0f}: {verdict}")
            rows.append(row)
        L += [_table(["against", "its runs", *plan.arenas], rows), ""]

    if learned:
        L += ["## Learning curves", ""]
        if curves_png in written:
            L += [f"![learning curves]({rel}/{curves_png.name})", "",
                  "Training success (the rolling mean over 50 episodes the agent flew; PPO: over its recent episodes) "
                  "and greedy validation success (on the validation layouts, every `eval_every` episodes; bc and "
                  "d3qn-lfd also every `demo_eval_updates` updates on the demonstrations alone), against the "
                  "run's episodes (the teacher's demonstrations counted) and its wall-clock minutes. Each line is the "
                  "mean over the method's seeds where all of them reach, the band their range.", ""]
        else:
            L += ["No learning curve to draw (no run folder holds curves.csv or ppo.csv).", ""]

    if plan.trajectory_cells and plan.trajectory_layouts:
        L += ["## Trajectories", ""]
        if traj_png in written:
            L += [f"![trajectories]({rel}/{traj_png.name})", "",
                  f"Top-down paths of every method on the first {plan.trajectory_layouts} evaluation "
                  f"layout{'s' if plan.trajectory_layouts > 1 else ''} of "
                  + ", ".join(f"{a} (seed {s})" for a, s in plan.trajectory_cells)
                  + " (the first episodes of the tables above), each learned method's first run. The path ends in "
                  "a dot at the goal, a cross at a collision (or out of the arena), a square at the time limit.", ""]
        else:
            L += ["No trajectories recorded (their jobs did not finish).", ""]

    problems = [p for m in plan.methods for p in data[m.name]["missing"]]
    failed = [r for r in results.values() if r.get("status") in ("failed", "blocked")]
    if problems or failed:
        L += ["## Missing", "",
              "Cells with no figure, and the jobs that failed (their logs are in "
              f"`{plan.runs_dir / 'jobs'}`):", ""]
        L += [f"- {p}" for p in problems]
        L += [f"- job `{r['name']}`: {r['status']}: {r.get('error')}" for r in failed]
        L.append("")
    plan.out.parent.mkdir(parents=True, exist_ok=True)
    plan.out.write_text("\n".join(L).rstrip() + "\n")
    written.insert(0, plan.out)
    return written


def _g(v) -> str:
    return "-" if v is None else f"{float(v):g}"


def _int(v) -> str:
    return "-" if v is None else f"{int(v):,}"


def _signed(v: float) -> str:
    if v is None or not math.isfinite(v):
        return "-"
    return f"{100 * v:+.0f} pts"


# -- pictures --------------------------------------------------------------------------------------------


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _colors(names: list[str]) -> dict[str, tuple]:
    """A colour per method: tab10's for up to ten, else tab20's dark shades first, then the light ones."""
    import matplotlib

    if len(names) <= 10:
        cmap = matplotlib.colormaps["tab10"]
        return {n: cmap(i) for i, n in enumerate(names)}
    cmap = matplotlib.colormaps["tab20"]
    shades = [2 * i for i in range(10)] + [2 * i + 1 for i in range(10)]
    return {n: cmap(shades[i % 20]) for i, n in enumerate(names)}


def _legend_below(fig, axes, top: float = 0.95) -> None:
    """One legend of every labelled line, under the panels."""
    handles: dict = {}
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(lab, h)
    if handles:
        fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=min(4, len(handles)), fontsize=8,
                   frameon=False)
    rows = math.ceil(len(handles) / 4) if handles else 0
    fig.tight_layout(rect=(0, min(0.3, 0.02 + 0.035 * rows), 1, top))


def _mean_band(curves: list[tuple[list, list]], points: int = 200):
    """Curves (x, y) on a common grid up to the shortest one's end: (grid, mean, low, high), or None."""
    curves = [(np.asarray(x, float), np.asarray(y, float)) for x, y in curves if len(x) >= 1]
    if not curves:
        return None
    if len(curves) == 1 or min(len(x) for x, _ in curves) < 2:
        x, y = curves[0]
        return x, y, y, y
    end = min(x[-1] for x, _ in curves)
    start = max(x[0] for x, _ in curves)
    if end <= start:
        x, y = curves[0]
        return x, y, y, y
    grid = np.linspace(start, end, points)
    ys = np.array([np.interp(grid, x, y) for x, y in curves])
    return grid, ys.mean(axis=0), ys.min(axis=0), ys.max(axis=0)


def plot_learning_curves(plan: Plan, png: Path) -> bool:
    """Success against episodes and against wall-clock minutes, every learned method on one figure."""
    learned = [m for m in plan.methods if m.kind != "apf" and plan.runs.get(m.name)]
    curves = {m.name: [read_curves(r) for r in plan.runs[m.name] if r.path.exists()] for m in learned}
    if not any(c["success"] or c["validation"] for cs in curves.values() for c in cs):
        return False
    plt = _pyplot()
    colors = _colors([m.name for m in learned])
    fig, axes = plt.subplots(2, 2, figsize=(15, 9), sharey=True)
    for m in learned:
        cs, color = curves[m.name], colors[m.name]
        for col, xkey, vkey in ((0, "episodes", "val_episodes"), (1, "minutes", "val_minutes")):
            band = _mean_band([(c[xkey], c["success"]) for c in cs if c["success"]])
            if band is not None:
                x, mean, lo, hi = band
                axes[0, col].plot(x, mean, color=color, lw=1.6, label=m.name)
                if len(cs) > 1:
                    axes[0, col].fill_between(x, lo, hi, color=color, alpha=0.15, lw=0)
            for i, c in enumerate(cs):
                if c["validation"]:
                    axes[1, col].plot(c[vkey], c["validation"], "o-", ms=3, lw=1, color=color,
                                      label=m.name if i == 0 else None)
    titles = (("training success (rolling mean of 50 agent episodes)", "episode"),
              ("training success (rolling mean of 50 agent episodes)", "wall-clock minutes"),
              ("greedy validation success", "episode"), ("greedy validation success", "wall-clock minutes"))
    for ax, (title, xlabel) in zip(axes.flat, titles):
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(xlabel)
        ax.set_ylim(-0.02, 1.02)
        ax.grid(True, lw=0.3, alpha=0.5)
    fig.suptitle(f"learning curves: {plan.minutes:g} min per run, seeds {', '.join(map(str, plan.seeds))} (mean of the "
                 "seeds, band: their range)")
    _legend_below(fig, axes.flat)
    fig.savefig(png, dpi=80)
    plt.close(fig)
    return True


def plot_trajectories(plan: Plan, png: Path) -> bool:
    """Every method's path on each of the same few layouts, one panel per layout."""
    from matplotlib.patches import Circle, Rectangle

    from tello_npe.flight.replay_plot import _obstacle_patch
    from tello_npe.arena import Box, Cylinder

    per_method = {}
    for name, (_, path) in plan.trajectory_jobs.items():
        if path.exists():
            per_method[name] = json.loads(path.read_text())["episodes"]
    if not per_method:
        return False
    panels: dict[tuple[str, int], dict] = {}
    for episodes in per_method.values():
        for ep in episodes:
            panels.setdefault((ep["arena_name"], ep["seed"]), ep)
    keys = list(panels)
    cols = min(len(keys), max(2, plan.trajectory_layouts))
    rows_n = math.ceil(len(keys) / cols)
    plt = _pyplot()
    colors = _colors(list(per_method))
    fig, axes = plt.subplots(rows_n, cols, figsize=(6.5 * cols, 4.8 * rows_n + 1.5), squeeze=False)
    marks = {"success": "o", "collision": "X", "out_of_bounds": "X", "timeout": "s"}
    for ax, key in zip(axes.flat, keys):
        ep0 = panels[key]
        (x0, y0), (x1, y1) = ep0["bounds"]
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, lw=2, ec="black"))
        for o in ep0["obstacles"]:
            shape = (Cylinder(o["x"], o["y"], o["radius"], o["height"]) if o["shape"] == "cylinder" else
                     Box(o["x"], o["y"], tuple(o["size"]), o["yaw"]))
            ax.add_patch(_obstacle_patch(shape, fc="0.82", ec="0.3", lw=1, zorder=2))
        ax.plot(*ep0["goal"], "*", ms=16, color="tab:orange", mec="0.2", zorder=6)
        ax.add_patch(Circle(ep0["goal"], ep0["goal_radius"], fill=False, ec="tab:orange", lw=1.2))
        ax.plot(*ep0["path"][0], "^", ms=9, color="tab:blue", zorder=6)
        for name, episodes in per_method.items():
            for ep in episodes:
                if (ep["arena_name"], ep["seed"]) != key:
                    continue
                p = np.asarray(ep["path"])
                ax.plot(p[:, 0], p[:, 1], "-", lw=1.4, color=colors[name], zorder=4, label=name)
                ax.plot(p[-1, 0], p[-1, 1], marks.get(ep["outcome"], "d"), ms=8, color=colors[name], mec="0.1",
                        zorder=5)
        ax.set_xlim(x0 - 0.3, x1 + 0.3)
        ax.set_ylim(y0 - 0.3, y1 + 0.3)
        ax.set_aspect("equal")
        ax.grid(True, lw=0.3, alpha=0.5)
        ax.set_title(f"{key[0]}, layout seed {key[1]}", fontsize=10)
    for ax in list(axes.flat)[len(keys):]:
        ax.axis("off")
    fig.suptitle("trajectories (dot: goal reached, cross: collision, square: time limit; triangle: start)")
    _legend_below(fig, list(axes.flat), top=0.94)
    fig.savefig(png, dpi=80)
    plt.close(fig)
    return True


# -- CLI -------------------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--methods", default="all",
                        help=f"comma-separated: {', '.join(METHODS)}; or all, npe (both schedules), ppo (all six), "
                             "ppo-laser, ppo-camera (default all)")
    parser.add_argument("--seeds", default="0,1,2", help="training seeds, one run per method and seed (default 0,1,2)")
    parser.add_argument("--minutes", type=float, default=20.0,
                        help="wall-clock minutes per training run (tello-npe train --max-minutes; default 20)")
    parser.add_argument("--episodes", type=int, default=100, help="evaluation layouts per arena (default 100)")
    parser.add_argument("--arenas", default=DEFAULT_ARENAS,
                        help=f"arenas evaluated, comma-separated (default {DEFAULT_ARENAS}: the home arenas, the trap "
                             "room and a held-out family)")
    parser.add_argument("--eval-seeds", action="append", default=[], metavar="ARENA=SEED",
                        help="tello-npe eval --seed of an arena (default 0, trap 100: as comparison round 1)")
    parser.add_argument("--runs", default="runs/compare",
                        help="folder of the comparison's runs, models, trajectories and job results (default "
                             "runs/compare)")
    parser.add_argument("--out", default="docs/results.md",
                        help="the page to write; its pictures go to the folder of its name (docs/results/)")
    parser.add_argument("--reuse", action="append", default=[], metavar="METHOD=RUNDIR[,RUNDIR]",
                        help="evaluate these existing run folders as METHOD's runs instead of training it (e.g. "
                             "imitation=runs/cmp_imitation); repeatable")
    parser.add_argument("--method-seeds", action="append", default=[], metavar="METHOD=SEEDS",
                        help="train METHOD (a name or an alias such as ppo) with these seeds in place of --seeds "
                             "(e.g. ppo=0: the page says so, and the error of a method with one run is its "
                             "layouts' binomial error alone); repeatable")
    parser.add_argument("--jobs", type=int, default=2,
                        help="jobs at a time: the CPUs of the local Ray cluster (default 2, one per core here)")
    parser.add_argument("--address", default=None,
                        help="join a running Ray cluster (ray start --head; 'auto' or HOST:PORT) instead of starting "
                             "a local one; the runs folder must be on a file system every node sees")
    parser.add_argument("--train-args", default="",
                        help="extra flags for every tello-npe train, one string (e.g. \"--eval-every 0\"; one flag "
                             "alone: --train-args=--FLAG); not "
                             "--seed, --max-minutes, --out, --config")
    parser.add_argument("--trajectories", default="complex,trap",
                        help="arenas whose first layouts every method flies again for the trajectory picture "
                             "(default complex,trap; empty: none)")
    parser.add_argument("--trajectory-layouts", type=int, default=2, help="layouts per such arena (default 2)")
    parser.add_argument("--progress-every", type=float, default=60.0,
                        help="seconds between progress lines of the running jobs (default 60)")
    parser.add_argument("--dry-run", action="store_true", help="print the jobs and which are done; run nothing")


def run(args: argparse.Namespace) -> int:
    try:
        plan = make_plan(args)
    except (CompareError, JobError) as e:
        print(f"tello-npe compare: error: {e}", file=sys.stderr)
        return 2
    runner = Runner(plan.runs_dir / "jobs", jobs=args.jobs, address=args.address, progress_every=args.progress_every)
    if args.dry_run:
        for j in plan.jobs:
            why = runner._still_done(j)
            print(f"{j.name}: {'done' if why is None else 'to run (' + why + ')'}: {shlex.join(j.command)}")
        return 0
    try:
        results = runner.run(plan.jobs)
    except JobError as e:
        print(f"tello-npe compare: error: {e}", file=sys.stderr)
        return 2
    written = write_page(plan, results, runner)
    print(f"jobs: {summary_line(results)}; {len(runner.ran)} ran now, {len(results) - len(runner.ran)} were done "
          "before")
    print("wrote " + ", ".join(str(p) for p in written))
    return 0 if all(r["status"] == "done" for r in results.values()) else 1


if __name__ == "__main__":
    if sys.argv[1:2] == ["trajectories"]:
        sys.exit(trajectories_main(sys.argv[2:]))
    print("python -m tello_npe.learn.compare trajectories ...: the recorder of `tello-npe compare`", file=sys.stderr)
    sys.exit(2)
