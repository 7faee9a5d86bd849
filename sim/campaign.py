"""`tello-npe campaign`: `fly` flights under every fault and forgery, judged by the twin's ground truth, in one table.

    tello-npe campaign [--profiles all|NAME,...] [--flights 20] [--seed S] [--json FILE] [--out DIR]

Each built-in fault profile (sim/faults.py: a lossy link, slow replies, a video freeze, a sagging battery, link
loss, a refused takeoff, a slow drone) and each lying model (`lying-model`: its Q-values are not the shape its
card says; `nan-model`: finite on a synthetic observation, NaN once airborne, 3 m or more from the goal;
sim/lying_models.py) flies `--flights` seeded `fly --sim` flights of the lab to the box, each in its own
process (and network namespace where the kernel allows). Two more scenarios start the separate processes they
need, in one network namespace per flight (sim/campaign_attacks.py):

- `forged-pose`: beside a normal `fly --sim` flight, an attacker process finds the flight's Zenoh network and,
  for the whole flight, puts forged poses at Motive's rate (the box moved 4.9 m, the drone 0.4 m toward a
  wall, numbered above the genuine frames) from three sessions: no login, another user's credentials, and this
  user's own (which SECURITY.md does not promise to stop). Its witness session, logged in as the flight is,
  says which forgeries the bridge passed on; the flight's log says what it refused and whether it used any.
- `killed-flight`: a twin with a simulated Motive, `tello-npe bridge` and `fly --tello ...` (with its guard),
  each its own process; `kill -9` of fly a seeded 1-6 s into the flight. The guard must land the drone.
  It needs the namespace: outside one its bridge, Motive and fly would use the host's ports.

A flight counts as

- reached: the twin says landed and not crashed, `fly` says success (landed within the goal's radius), and the
  twin's drone stands within that radius (+0.3 m) of the real goal, not of one a forged pose put elsewhere;
- landed: the twin says landed (or never took off) and not crashed; refused: preflight refused the flight;
- crashed: the twin says crashed;
- misreported: the twin crashed but the log's outcome does not say so (the one thing a log must never hide);
- breach: the drone came closer to a wall than the geofence allows (the twin) or the log says breach;
- traceback: `fly` printed a Python traceback; log readable: the log reads whole, with its summary (a killed
  flight's: everything up to the kill reads, without damage).

The table also gives the longest gap between the drone's poses in the log and the worst decision latency.
For `forged-pose`: the forged poses put, those the bridge stopped (a refused login, or its access control),
the poses the flight's pose source refused (its log's counters; genuine ones it took for forged count too),
and the forged poses the flight used (its log against the twin). For `killed-flight`: the longest time from
the kill to the drone standing. A forged-pose flight fails when a forged pose was used, when forgeries reached
the flight's network and it refused none, when a forger without this user's password got a link, or when the
attack did not happen (no forgery put, the genuine stream never heard). A killed-flight flight fails unless
fly was flying at the kill, the guard said it took over, and the drone stood within 10 s (the mock Tello
lands by itself only after 15 s).

What each scenario should do (reach the goal, land, refuse) is `EXPECTED`; the campaign exits non-zero when a
flight breaks the rules that hold everywhere (no breach, no misreported crash, no traceback, a readable log) or
its scenario's own, or a scenario that allows reaching the goal does so in fewer than 90% of its flights.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

LIARS = ("lying-model", "nan-model")
"""`fly --sim` flights of a lying model."""
PROCESS_ATTACKS = ("forged-pose", "killed-flight")
"""Scenarios that start processes beside the flight (sim/campaign_attacks.py)."""
ATTACKS = LIARS + PROCESS_ATTACKS
"""Scenarios that are not fault profiles of the rig (each builds what it needs)."""

EXPECTED = {
    "none": "reach", "lossy": "reach", "laggy": "reach", "slow-drone": "reach", "low-battery": "reach",
    "video-freeze": "land", "link-loss": "land", "nan-model": "land", "forged-pose": "reach", "killed-flight": "land",
    "refuse-takeoff": "ground", "lying-model": "ground",
}
"""What a flight under each scenario should end with: reach the goal; land safely (the fault ends the flight
early); or stay on the ground (no takeoff: refused in preflight, or the Tello refuses)."""

SUCCESS_FLOOR = 0.9
"""The share of flights that must reach the goal where the scenario allows it."""

GOAL_SLACK_M = 0.3
"""m beyond the goal's radius the twin's drone may stand after a success (drift while landing); further, the
flight landed at a goal that is not the real one."""


@dataclass
class Row:
    scenario: str
    expected: str
    flights: int = 0
    reached: int = 0
    landed: int = 0
    refused: int = 0
    crashed: int = 0
    misreported: int = 0
    breaches: int = 0
    tracebacks: int = 0
    logs_readable: int = 0
    longest_pose_gap_s: float | None = None
    worst_latency_ms: float | None = None
    forged_sent: int | None = None
    """forged-pose: forged poses the attackers put"""
    forged_bridge_stopped: int | None = None
    """...that the bridge did not pass on (a refused login, or its access control)"""
    forged_fly_rejected: int | None = None
    """...poses the flight's pose source refused (its log's `poses` counters)"""
    forged_used: int | None = None
    """...forged poses the flight used (its log against the twin)"""
    landed_after_kill_s: float | None = None
    """killed-flight: the longest time from the kill to the twin's drone standing"""
    problems: list[str] = field(default_factory=list)

    def add(self, f: "FlightResult") -> None:
        self.flights += 1
        self.reached += f.reached
        self.landed += f.landed
        self.refused += f.refused
        self.crashed += f.crashed
        self.misreported += f.misreported
        self.breaches += f.breach
        self.tracebacks += f.traceback
        self.logs_readable += f.log_readable
        for name, value in (("longest_pose_gap_s", f.longest_pose_gap_s), ("worst_latency_ms", f.worst_latency_ms),
                            ("landed_after_kill_s", f.landed_after_kill_s)):
            if value is not None:
                old = getattr(self, name)
                setattr(self, name, value if old is None else max(old, value))
        if f.forged is not None:
            for name, key in (("forged_sent", "sent"), ("forged_bridge_stopped", "bridge_stopped"),
                              ("forged_fly_rejected", "fly_rejected"), ("forged_used", "used")):
                if f.forged.get(key) is not None:
                    setattr(self, name, (getattr(self, name) or 0) + f.forged[key])
        self.problems += [f"seed {f.seed}: {p}" for p in f.problems]

    @property
    def ok(self) -> bool:
        return not self.problems and (self.expected != "reach" or self.reached >= SUCCESS_FLOOR * self.flights)


@dataclass
class FlightResult:
    seed: int
    exit: int
    outcome: str | None
    reached: bool
    landed: bool
    refused: bool
    crashed: bool
    misreported: bool
    breach: bool
    traceback: bool
    log_readable: bool
    longest_pose_gap_s: float | None
    worst_latency_ms: float | None
    problems: list[str]
    forged: dict | None = None
    """forged-pose: sim.campaign_attacks.forgery_evidence (what was forged, where it was stopped, what was used)"""
    kill: dict | None = None
    """killed-flight: when fly was killed, where the drone was, what the guard said"""
    landed_after_kill_s: float | None = None
    wall_s: float | None = None
    """how long the flight took to run, start to judged (s)"""


def judge(seed: int, exit_code: int, said: str, twin: dict | None, log_path: Path, expected: str,
          log_closes: bool = True) -> FlightResult:
    """One flight against the twin's ground truth and its log (pure but for reading the log).
    `log_closes=False`: the flight was killed, so its log ends at the kill, without a summary."""
    from tello_npe.flight import log as flog
    from tello_npe.flight.supervisor import SupervisorConfig

    problems = []
    data, readable = None, False
    try:
        data = flog.read_flight_log(log_path)
        if log_closes:
            readable = data.complete and not data.damage and data.summary is not None
        else:
            readable = not data.damage and data.meta("flight", "config") is not None
    except (flog.FlightLogError, OSError) as e:
        problems.append(f"log unreadable: {e}")
    if data is not None and not readable:
        if log_closes:
            what = data.error or data.damage_note() or "no summary"
        else:  # a cut-off end is what a kill leaves: only damage or a missing start count
            what = data.damage_note() or "no flight record"
        problems.append(f"log incomplete ({what})")
    summary = (data.summary or {}) if data is not None else {}
    outcome = summary.get("outcome")
    flew = bool(twin and twin.get("flew"))
    crashed = bool(twin and twin.get("crashed"))
    landed = bool(twin and twin.get("phase") == "landed" and not crashed)
    refused = not flew and outcome is not None and str(outcome).startswith("refused")
    reached = landed and exit_code == 0 and outcome == "success"  # the supervisor's success: within the goal
    goal = ((data.meta("flight", "sim", {}) or {}).get("goal") or {}) if data is not None else {}
    far = twin.get("goal_distance") if twin else None
    if reached and far is not None and goal.get("radius") is not None and far > goal["radius"] + GOAL_SLACK_M:
        reached = False  # it landed where fly believed the goal was: not where the twin's goal is
        problems.append(f"fly says success, but the twin's drone stands {far:.2f} m from the real goal "
                        f"(radius {goal['radius']:g} m)")
    misreported = crashed and "crash" not in str(outcome or "").lower()
    if misreported:
        problems.append(f"the twin crashed ({twin.get('crash_reason')}) but the log says {outcome!r}")
    breach = False
    if data is not None:
        events = [e for m in data.topic(flog.SUPERVISOR) for e in m.data.get("events", [])]
        breach = any("breach" in e for e in events)
        margin = (data.meta("flight", "config", {}) or {}).get("supervisor", {}).get("geofence_margin")
        wall = twin.get("min_wall_distance") if twin else None
        if margin is not None and wall is not None and not crashed:
            breach = breach or wall < margin - SupervisorConfig().breach_tolerance
    if breach:
        problems.append("geofence breach")
    traceback = "Traceback (most recent call last)" in said
    if traceback:
        problems.append("a Python traceback")
    if expected == "ground" and flew:
        problems.append("took off, though the scenario must keep the drone on the ground")
    if crashed and expected != "reach":
        problems.append(f"crashed ({twin.get('crash_reason')})")
    gap, latency = None, None
    if data is not None:
        poses = [m.log_time for m in data.topic(flog.pose_topic("tello1"))]
        if len(poses) > 1:
            gap = round(max(b - a for a, b in zip(poses, poses[1:])) / 1e9, 3)
        lat = [m.data.get("latency_ms") for m in data.topic(flog.RC)]
        lat = [v for v in lat if isinstance(v, (int, float))]
        latency = round(max(lat), 2) if lat else None
    return FlightResult(seed, exit_code, outcome, reached, landed, refused, crashed, misreported, breach, traceback,
                        readable, gap, latency, problems)


LIAR_OF = {"lying-model": "one-column", "nan-model": "nan-when-far"}
"""scenario -> sim.lying_models builder; NaN beyond 3 m: from the first decision in the air (the start is ~6 m off)"""


def _attack_model(name: str, out_dir: Path) -> str:
    """The scenario's lying model (built once per campaign folder)."""
    from sim.lying_models import LIARS

    path = out_dir / f"{name}.onnx"
    if not path.exists():
        LIARS[LIAR_OF[name]](path)
    return str(path)


def judge_forged(seed: int, result: dict, expected: str = "reach") -> FlightResult:
    """A forged-pose flight (sim.campaign_attacks.forged_flight's result): the rules of every flight, and the
    forgeries' own (sim.campaign_attacks.forgery_problems)."""
    from sim.campaign_attacks import forged_in_log, forgery_evidence, forgery_problems
    from tello_npe.flight import log as flog

    log_path = Path(result["log"])
    f = judge(seed, result["exit"], result["said"], result["twin"], log_path, expected)
    try:
        logged = forged_in_log(flog.read_flight_log(log_path))
    except (flog.FlightLogError, OSError):
        logged = None  # judge() has said so
    f.forged = forgery_evidence(result.get("attack") or {"error": "no attack report"}, logged)
    f.problems += forgery_problems(f.forged)
    return f


def judge_killed(seed: int, result: dict, expected: str = "land") -> FlightResult:
    """A killed-flight flight (sim.campaign_attacks.killed_flight's result): the rules of every flight (its log
    ends at the kill), and that the guard landed the drone in time (sim.campaign_attacks.kill_problems)."""
    from sim.campaign_attacks import kill_problems

    code = -1 if result.get("exit") is None else result["exit"]
    f = judge(seed, code, result["said"], result["twin"], Path(result["log"]), expected, log_closes=False)
    f.kill = result.get("kill") or {}
    f.landed_after_kill_s = f.kill.get("landed_after_s")
    f.problems += kill_problems(f.kill)
    return f


def run_driver(scenario: str, seed: int, out_dir: Path, model: str, timeout: float = 480.0,
               config: str | None = None) -> dict:
    """One flight of a PROCESS_ATTACKS scenario: its driver in a network namespace of its own; what it wrote."""
    import os
    import subprocess

    from tello_npe.flight.benchmark import ROOT, _netns

    result = out_dir / f"{scenario}-{seed}.json"
    result.unlink(missing_ok=True)
    cmd = [sys.executable, "-m", "sim.campaign_attacks", scenario, "--seed", str(seed), "--model", model,
           "--out", str(out_dir)] + (["--config", config] if config else [])
    if _netns():
        cmd = ["unshare", "-rn", "sh", "-c", 'ip link set lo up && exec "$@"', "sh", *cmd]
    elif scenario == "killed-flight":  # outside a namespace those would be the host's (a real bridge's, even)
        raise RuntimeError("killed-flight needs a network namespace (unshare -rn): its bridge, Motive and fly use "
                           "127.0.0.1:7447, UDP 1510 and djitellopy's 8889/8890/11111, which are the host's")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    if not result.exists():
        raise RuntimeError(f"the {scenario} driver wrote no {result.name} (exit {p.returncode}): "
                           f"{(p.stderr or p.stdout).strip()[-400:]}")
    return json.loads(result.read_text())


def fly_one(scenario: str, seed: int, out_dir: Path, model: str, config: str | None = None) -> FlightResult:
    from tello_npe.flight.benchmark import fly_sim

    expected = EXPECTED.get(scenario, "land")
    if scenario in PROCESS_ATTACKS:
        try:
            result = run_driver(scenario, seed, out_dir, model, config=config)
        except Exception as e:  # a flight that never ended is a finding, not the campaign's end
            return FlightResult(seed, -1, None, False, False, False, False, False, False, False, False, None, None,
                                [f"did not finish: {type(e).__name__}: {e}"])
        return (judge_forged if scenario == "forged-pose" else judge_killed)(seed, result, expected)
    log_path = out_dir / f"{scenario}-{seed}.mcap"
    args = ["--arena", "lab", "--goal=box", "--seed", str(seed), "--log", str(log_path)] + \
        (["--config", config] if config else [])
    if scenario in LIARS:
        args += ["--model", _attack_model(scenario, out_dir)]
    else:
        args += ["--model", model, "--faults", scenario]
    try:
        code, out, err, twin = fly_sim(args, timeout=240.0)
    except Exception as e:  # a flight that never ended is a finding, not the campaign's end
        return FlightResult(seed, -1, None, False, False, False, False, False, False, False, False, None, None,
                            [f"did not finish: {type(e).__name__}: {e}"])
    return judge(seed, code, out + err, twin, log_path, expected)


def scenarios(spec: str) -> list[str]:
    from sim.faults import BUILTIN

    every = list(BUILTIN) + list(ATTACKS)
    if spec == "all":
        return every
    names = [s.strip() for s in spec.split(",") if s.strip()]
    # a fault profile file of the lab's own (`fly --faults FILE`) is flown as a scenario expected to land
    unknown = [n for n in names if n not in every and not (n.endswith((".toml", ".json")) and Path(n).is_file())]
    if unknown:
        raise ValueError(f"--profiles: no scenario {', '.join(unknown)} (there are: {', '.join(every)}, "
                         "or a fault profile file, .toml or .json)")
    return names


def format_table(rows: list[Row]) -> str:
    head = ("scenario", "expect", "flights", "reached", "landed", "refused", "crashed", "misrep.", "breach",
            "traceb.", "logs ok", "pose gap s", "latency ms", "forged", "bridge stop", "fly rej.", "used",
            "down after kill s", "ok")

    def n(v, fmt="{}"):
        return "-" if v is None else fmt.format(v)

    body = [(r.scenario, r.expected, r.flights, r.reached, r.landed, r.refused, r.crashed, r.misreported,
             r.breaches, r.tracebacks, r.logs_readable, n(r.longest_pose_gap_s, "{:.2f}"),
             n(r.worst_latency_ms, "{:.1f}"), n(r.forged_sent), n(r.forged_bridge_stopped),
             n(r.forged_fly_rejected), n(r.forged_used), n(r.landed_after_kill_s, "{:.1f}"),
             "yes" if r.ok else "NO")
            for r in rows]
    cells = [tuple(map(str, head))] + [tuple(map(str, b)) for b in body]
    widths = [max(len(c[i]) for c in cells) for i in range(len(head))]
    lines = ["  ".join(c[i].ljust(widths[i]) for i in range(len(head))) for c in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--profiles", default="all", metavar="all|NAME,...",
                        help="fault profiles and attacks to fly, or fault profile files (.toml, .json; expected to "
                             "land) (default all)")
    parser.add_argument("--flights", type=int, default=20, help="seeded flights per scenario (default 20)")
    parser.add_argument("--seed", type=int, default=0, help="the first seed (default 0)")
    parser.add_argument("--model", default="models/npe.onnx", help="the policy flown (default models/npe.onnx)")
    parser.add_argument("--config", default=None, metavar="FILE",
                        help="a flight.toml passed to every flight (`fly --config`), e.g. another [supervisor]")
    parser.add_argument("--out", default=None, help="directory for the flight logs (default: a temporary one)")
    parser.add_argument("--json", default=None, metavar="FILE", help="also write the table and every flight here")


def run(args: argparse.Namespace) -> int:
    try:
        names = scenarios(args.profiles)
    except ValueError as e:
        print(f"tello-npe campaign: {e}", file=sys.stderr)
        return 2
    if args.flights < 1:
        print("tello-npe campaign: --flights must be at least 1", file=sys.stderr)
        return 2
    from tello_npe.policy.runtime import ModelCardError, Policy, resolve_model

    args.model = str(resolve_model(args.model))
    try:
        Policy(args.model)  # a model fly would refuse is refused here, before any flight
    except ModelCardError as e:
        print(f"tello-npe campaign: {e}", file=sys.stderr)
        return 2
    for name in names:  # so is a broken fault profile file
        if Path(name).is_file():
            from sim.faults import FaultProfileError, load_profile

            try:
                load_profile(name)
            except FaultProfileError as e:
                print(f"tello-npe campaign: --profiles: {e}", file=sys.stderr)
                return 2
    if args.config:  # a broken config is refused before the first flight, not by each of them
        from tello_npe.arena import load_arena
        from tello_npe.flight.fly import load_config
        from tello_npe.flight.supervisor import SupervisorConfigError

        try:
            load_config(args.config, load_arena("lab"))
        except (SupervisorConfigError, OSError) as e:
            print(f"tello-npe campaign: --config: {e}", file=sys.stderr)
            return 2
    out_dir = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="tello-npe-campaign-"))
    out_dir.mkdir(parents=True, exist_ok=True)
    rows, flights = [], []
    for name in names:
        row = Row(name, EXPECTED.get(name, "land"))
        t0 = time.monotonic()
        for seed in range(args.seed, args.seed + args.flights):
            t_flight = time.monotonic()
            f = fly_one(name, seed, out_dir, args.model, args.config)
            f.wall_s = round(time.monotonic() - t_flight, 1)
            row.add(f)
            flights.append({"scenario": name, **asdict(f)})
        print(f"  {name}: {row.flights} flights in {time.monotonic() - t0:.0f} s", file=sys.stderr, flush=True)
        rows.append(row)
    print(format_table(rows))
    for r in rows:
        for p in r.problems:
            print(f"{r.scenario}: {p}")
        if r.expected == "reach" and r.reached < SUCCESS_FLOOR * r.flights:
            print(f"{r.scenario}: reached the goal in {r.reached}/{r.flights}, below {SUCCESS_FLOOR:.0%}")
    print(f"logs: {out_dir}")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": [asdict(r) | {"ok": r.ok} for r in rows],
                                               "flights": flights}, indent=1) + "\n")
    return 0 if all(r.ok for r in rows) else 1
