"""`tello-npe campaign`: `fly --sim` flights under every fault, judged by the twin's ground truth, in one table.

    tello-npe campaign [--profiles all|NAME,...] [--flights 20] [--seed S] [--json FILE] [--out DIR]

Each built-in fault profile (sim/faults.py: a lossy link, slow replies, a video freeze, a sagging battery, link
loss, a refused takeoff, a slow drone) and each lying model (`lying-model`: its Q-values are not the shape its
card says; `nan-model`: finite on a synthetic observation, NaN once airborne, 3 m or more from the goal; sim/lying_models.py)
flies `--flights` seeded flights of the lab to the box, each in its own process (and network namespace where
the kernel allows). Forged poses and a killed flight process are not flights of this table: their tests
(tests/test_pose_checks.py, tests/test_zenoh_auth.py, tests/test_guard.py) start the separate processes they
need. A flight counts as

- reached: the twin says landed and not crashed, and `fly` says success (landed within the goal's radius);
- landed: the twin says landed (or never took off) and not crashed; refused: preflight refused the flight;
- crashed: the twin says crashed;
- misreported: the twin crashed but the log's outcome does not say so (the one thing a log must never hide);
- breach: the drone came closer to a wall than the geofence allows (the twin) or the log says breach;
- traceback: `fly` printed a Python traceback; log readable: the log reads whole, with its summary.

The table also gives the longest gap between the drone's poses in the log and the worst decision latency.
What each profile should do (reach the goal, land, refuse) is `EXPECTED`; the campaign exits non-zero when a
flight breaks the rules that hold everywhere (no breach, no misreported crash, no traceback, a readable log) or a
profile that allows reaching the goal does so in fewer than 90% of its flights.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

ATTACKS = ("lying-model", "nan-model")
"""Scenarios that are not fault profiles of the rig (each builds what it needs)."""

EXPECTED = {
    "none": "reach", "lossy": "reach", "laggy": "reach", "slow-drone": "reach", "low-battery": "reach",
    "video-freeze": "land", "link-loss": "land", "nan-model": "land",
    "refuse-takeoff": "ground", "lying-model": "ground",
}
"""What a flight under each scenario should end with: reach the goal; land safely (the fault ends the flight
early); or stay on the ground (no takeoff: refused in preflight, or the Tello refuses)."""

SUCCESS_FLOOR = 0.9
"""The share of flights that must reach the goal where the scenario allows it."""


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
        for name, value in (("longest_pose_gap_s", f.longest_pose_gap_s), ("worst_latency_ms", f.worst_latency_ms)):
            if value is not None:
                old = getattr(self, name)
                setattr(self, name, value if old is None else max(old, value))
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


def judge(seed: int, exit_code: int, said: str, twin: dict | None, log_path: Path, expected: str) -> FlightResult:
    """One flight against the twin's ground truth and its log (pure but for reading the log)."""
    from tello_npe.flight import log as flog
    from tello_npe.flight.supervisor import SupervisorConfig

    problems = []
    data, readable = None, False
    try:
        data = flog.read_flight_log(log_path)
        readable = data.complete and not data.damage and data.summary is not None
    except (flog.FlightLogError, OSError) as e:
        problems.append(f"log unreadable: {e}")
    if data is not None and not readable:
        problems.append(f"log incomplete ({data.error or data.damage_note() or 'no summary'})")
    summary = (data.summary or {}) if data is not None else {}
    outcome = summary.get("outcome")
    flew = bool(twin and twin.get("flew"))
    crashed = bool(twin and twin.get("crashed"))
    landed = bool(twin and twin.get("phase") == "landed" and not crashed)
    refused = not flew and outcome is not None and str(outcome).startswith("refused")
    reached = landed and exit_code == 0 and outcome == "success"  # the supervisor's success: within the goal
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


def fly_one(scenario: str, seed: int, out_dir: Path, model: str) -> FlightResult:
    from tello_npe.flight.benchmark import fly_sim

    log_path = out_dir / f"{scenario}-{seed}.mcap"
    args = ["--arena", "lab", "--goal=box", "--seed", str(seed), "--log", str(log_path)]
    if scenario in ATTACKS:
        args += ["--model", _attack_model(scenario, out_dir)]
    else:
        args += ["--model", model, "--faults", scenario]
    try:
        code, out, err, twin = fly_sim(args, timeout=240.0)
    except Exception as e:  # a flight that never ended is a finding, not the campaign's end
        return FlightResult(seed, -1, None, False, False, False, False, False, False, False, False, None, None,
                            [f"did not finish: {type(e).__name__}: {e}"])
    return judge(seed, code, out + err, twin, log_path, EXPECTED.get(scenario, "land"))


def scenarios(spec: str) -> list[str]:
    from sim.faults import BUILTIN

    every = list(BUILTIN) + list(ATTACKS)
    if spec == "all":
        return every
    names = [s.strip() for s in spec.split(",") if s.strip()]
    unknown = [n for n in names if n not in every]
    if unknown:
        raise ValueError(f"--profiles: no scenario {', '.join(unknown)} (there are: {', '.join(every)})")
    return names


def format_table(rows: list[Row]) -> str:
    head = ("scenario", "expect", "flights", "reached", "landed", "refused", "crashed", "misrep.", "breach",
            "traceb.", "logs ok", "pose gap s", "latency ms", "ok")
    body = [(r.scenario, r.expected, r.flights, r.reached, r.landed, r.refused, r.crashed, r.misreported,
             r.breaches, r.tracebacks, r.logs_readable,
             "-" if r.longest_pose_gap_s is None else f"{r.longest_pose_gap_s:.2f}",
             "-" if r.worst_latency_ms is None else f"{r.worst_latency_ms:.1f}", "yes" if r.ok else "NO")
            for r in rows]
    cells = [tuple(map(str, head))] + [tuple(map(str, b)) for b in body]
    widths = [max(len(c[i]) for c in cells) for i in range(len(head))]
    lines = ["  ".join(c[i].ljust(widths[i]) for i in range(len(head))) for c in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--profiles", default="all", metavar="all|NAME,...",
                        help="fault profiles and attacks to fly (default all)")
    parser.add_argument("--flights", type=int, default=20, help="seeded flights per scenario (default 20)")
    parser.add_argument("--seed", type=int, default=0, help="the first seed (default 0)")
    parser.add_argument("--model", default="models/npe.onnx", help="the policy flown (default models/npe.onnx)")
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
    out_dir = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="tello-npe-campaign-"))
    out_dir.mkdir(parents=True, exist_ok=True)
    rows, flights = [], []
    for name in names:
        row = Row(name, EXPECTED.get(name, "land"))
        t0 = time.monotonic()
        for seed in range(args.seed, args.seed + args.flights):
            f = fly_one(name, seed, out_dir, args.model)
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
