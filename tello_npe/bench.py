"""`tello-npe bench`: the project's speed and success figures, measured now, in one table.

    tello-npe bench [--json FILE] [--only NAME,...]    every benchmark, short runs, one table
    tello-npe bench WHAT [OPTIONS]                      one benchmark with its own options and full output

WHAT is one of:
  env     environment steps per second with the camera on (twin + render + teacher), one process
  render  twin render time per frame at several sizes
  update  one training update of the Q-network, part by part (torch, one thread)
  dqn     training throughput of the npe loop against Stable-Baselines3's DQN, side by side (`tello-npe bench dqn --help`)
  mocap   NatNet parse cost, bridge latency, parser fuzzing (`tello-npe bench mocap --help`)
  tello   the mock Tello's video as djitellopy decodes it (`tello-npe bench tello --help`)
  flight  decision latency and success of real `fly --sim` flights (`tello-npe bench flight --help`)

The table runs each benchmark in a process of its own (djitellopy binds its UDP ports once per process, and a
benchmark's threads must not slow the next one) with short sizes: about four minutes on this machine class.
Each row is one figure: its median, its p99 where it has a distribution, the target, and what it is compared
with (a figure measured in the same run where there is one).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

# name -> (module, function taking argv list), for benchmarks that live beside their code
EXTERNAL = {
    "mocap": ("mocap.bench", "main"),
    "tello": ("sim.bench_tello", "main"),
    "flight": ("tello_npe.flight.benchmark", "main"),
    "update": ("tello_npe.learn.update_bench", "main"),
    "dqn": ("tello_npe.learn.throughput_bench", "main"),
}

DEFAULT_MODEL = "models/npe.onnx"


@dataclass(frozen=True)
class Figure:
    """One row of the table."""

    name: str
    median: float | None
    p99: float | None
    unit: str
    target: str
    compared: str = ""
    """what the figure is compared with (measured in the same run where possible)"""
    command: str = ""
    """the command that measures it in full"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("what", nargs="?", choices=["env", "render", *EXTERNAL], default=None,
                        help="one benchmark (default: all of them, short, as one table)")
    parser.add_argument("rest", nargs=argparse.REMAINDER,
                        help="the benchmark's own options (env/render: --arena, --image-size, --frame-stack, "
                             "--steps, --repeats; others: see `tello-npe bench WHAT --help`)")
    parser.add_argument("--json", default=None, metavar="FILE", help="the table: also write its rows here")
    parser.add_argument("--only", default=None, metavar="NAMES",
                        help=f"the table: only these benchmarks (comma-separated from {', '.join(TABLE)})")


def _own_options(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="tello-npe bench env|render")
    p.add_argument("--arena", default="simple", help="arena name or .toml")
    p.add_argument("--image-size", type=int, default=84, help="observation side, px")
    p.add_argument("--frame-stack", type=int, default=4, help="frames stacked")
    p.add_argument("--steps", type=int, default=5000, help="steps per repeat")
    p.add_argument("--repeats", type=int, default=3, help="repeats (the median is reported)")
    return p.parse_args(argv)


def _quantile(values, q: float) -> float | None:
    if not values:
        return None
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(q * (len(ordered) - 1))))]


def bench_env(arena: str, image_size: int, frame_stack: int, steps: int, repeats: int, quiet: bool = False) -> float:
    import numpy as np

    from sim.envs import TelloNPEEnv

    env = TelloNPEEnv(arena, image_size=image_size, frame_stack=frame_stack)
    rng = np.random.default_rng(0)
    rates, episodes = [], 0
    env.reset(seed=0)
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(steps):
            _, _, terminated, truncated, _ = env.step(rng.integers(0, 5, 2))
            if terminated or truncated:
                env.reset()
                episodes += 1
        rates.append(steps / (time.perf_counter() - start))
    env.close()
    best, median = max(rates), statistics.median(rates)
    if not quiet:
        print(f"env {arena} {image_size}x{image_size} RGB x{frame_stack}: median {median:,.0f} steps/s, "
              f"best {best:,.0f} (repeats {repeats} x {steps} steps, resets included: {episodes}; "
              f"random actions, teacher action computed every step)")
    return median


RENDER_SIZES = ((64, 64), (84, 84), (112, 112), (224, 224), (320, 240), (960, 720))


def render_times(arena: str, sizes=RENDER_SIZES) -> dict[tuple[int, int], list[float]]:
    """ms per frame for each (width, height), one render per sample."""
    from sim.twin import Twin
    from tello_npe.arena import load_arena

    out = {}
    with Twin(load_arena(arena), seed=0) as twin:
        twin.reset(flying=True)
        for w, h in sizes:
            n = 200 if w * h < 100_000 else 20
            twin.render(w, h)
            times = []
            for _ in range(n):
                t = time.perf_counter()
                twin.render(w, h)
                times.append((time.perf_counter() - t) * 1e3)
            out[(w, h)] = times
    return out


def bench_render(arena: str) -> None:
    for (w, h), times in render_times(arena).items():
        print(f"render {arena} {w}x{h}: median {statistics.median(times):.2f} ms, p99 {_quantile(times, 0.99):.2f} ms")


# -- the table: each entry measures in its own process and returns its rows ----------------------------------


def _figures_env() -> list[Figure]:
    rate = bench_env("simple", 84, 4, 2000, 3, quiet=True)
    return [Figure("environment steps/s, camera on, 84x84 RGB x4 (simple)", round(rate), None, "steps/s",
                   ">= 1,000", command="tello-npe bench env --arena simple")]


def _figures_render() -> list[Figure]:
    times = render_times("lab", ((48, 48), (320, 240)))
    return [Figure(f"twin render {w}x{h} (lab)", round(statistics.median(t), 3), round(_quantile(t, 0.99), 3),
                   "ms", "", command="tello-npe bench render --arena lab") for (w, h), t in times.items()]


def _figures_update() -> list[Figure]:
    from tello_npe.learn.update_bench import LAYOUTS, measure

    rows = measure(updates=100, layouts=(LAYOUTS[0], LAYOUTS[2]))
    (base_name, _, base), (name, _, each) = rows
    return [Figure("training update, batch 32, 48 px x 4, one thread", round(statistics.median(each), 2),
                   round(_quantile(each, 0.99), 2), "ms", "",
                   f"{base_name}: {statistics.median(base):.2f} ms", "tello-npe bench update")]


def _figures_dqn() -> list[Figure]:
    from tello_npe.learn.throughput_bench import measure

    m = measure(episodes=25, learning_starts=50)  # about 800 steps each, 250 updates
    ours, sb3 = m["ours"], m["sb3"]
    return [Figure(f"npe training loop, env steps/s ({m['arena']}, {m['image_size']} px x {m['frame_stack']}, batch "
                   f"{m['batch_size']}, update every {m['train_frequency']})", round(ours["steps_per_second"], 1), None,
                   "steps/s", ">= SB3 DQN", f"SB3 DQN, same network and env: {sb3['steps_per_second']:.1f}",
                   "tello-npe bench dqn --episodes 40 --repeats 3"),
            Figure("npe training loop, updates/s (same run)", round(ours["updates_per_second"], 1), None, "updates/s",
                   ">= SB3 DQN", f"SB3 DQN: {sb3['updates_per_second']:.1f}", "tello-npe bench dqn")]


def _figures_mocap() -> list[Figure]:
    from mocap import bench as mb
    from mocap import natnet as nn

    out = []
    if mb.DEFAULT_CAPTURE.is_file():
        frames = mb.capture_frames(mb.DEFAULT_CAPTURE)
        _, ours = mb.time_per_call(lambda d: nn.parse_frame(d, (3, 0)), frames, 0.5)
        compared = ""
        other, why = mb.natnet_pkg_parser()
        if other is not None:
            parse_with, version = other
            theirs = parse_with((3, 0))
            problem = mb.misreading(theirs, frames, (3, 0))
            if problem is None:
                _, t = mb.time_per_call(theirs, frames, 0.5)
                compared = f"natnet {version} (PyPI): {t * 1e6:.1f} us"
            else:
                compared = f"natnet {version} (PyPI) misreads it"
        out.append(Figure("NatNet parse, real Motive 3.0 frame", round(ours * 1e6, 2), None, "us", "<= 15",
                          compared, "tello-npe bench mocap parse"))
    m = mb.measure_latency(seconds=5.0)
    lat = m["latency_ms"]
    out.append(Figure("bridge latency, datagram -> Zenoh subscriber, 240 Hz", _round(_quantile(lat, 0.5), 3),
                      _round(_quantile(lat, 0.99), 3), "ms", "p99 <= 2", "",
                      "tello-npe bench mocap latency --seconds 20"))
    return out


def _figures_tello() -> list[Figure]:
    from sim import bench_tello

    r = bench_tello.bench(bench_tello.parse_arguments(["--seconds", "6"]))
    return [Figure("mock Tello video, render -> frame decoded in djitellopy, 960x720 30 fps",
                   r["latency_ms_p50"], r["latency_ms_p99"], "ms", "p50 <= 15",
                   f"{r['fps_delivered']} fps delivered; mock {r['mock_cpu_cores']} cores", "tello-npe bench tello")]


def _figures_flight() -> list[Figure]:
    import tempfile

    from tello_npe.flight import benchmark as fb

    out_dir = Path(tempfile.mkdtemp(prefix="tello-npe-bench-"))
    lat = fb.latency(DEFAULT_MODEL, 1, "lab", "box", out_dir)
    ok = fb.success(DEFAULT_MODEL, 3, "lab", "box", out_dir)
    started = time.monotonic()
    twin = fb.twin(DEFAULT_MODEL, 100, "lab", "box", surprise=2)
    twin_s = time.monotonic() - started
    return [
        Figure("flight decision latency, frame -> rc datagram (npe.onnx, 1 flight)", lat["latency_ms"]["p50"],
               lat["latency_ms"]["p99"], "ms", "p50 <= 2, p99 <= 5",
               f"{lat['decision_rate_hz']} decisions/s against {lat['video_rate_hz']} video frames/s",
               "tello-npe bench flight latency --model models/npe.onnx --flights 3"),
        Figure("policy inference (onnxruntime, one thread)", lat["inference_ms"]["p50"], lat["inference_ms"]["p99"],
               "ms", "", command="tello-npe bench flight latency --model models/npe.onnx"),
        Figure("fly --sim lab -> box reached (npe.onnx, seeds 0-2)", round(100 * ok["success_rate"]), None, "%",
               ">= 95", f"{ok['collisions']} collisions, min clearance {_round(ok['min_clearance_m'], 2)} m, "
               f"{ok['geofence_breaches']} geofence breaches",
               "tello-npe bench flight success --model models/npe.onnx --seeds 10 --arena lab --goal box"),
        Figure("the flights' stand-in, lab -> box, two unmapped boxes (npe.onnx, seeds 0-99)",
               round(100 * twin["success_rate"]), None, "%", ">= 95 (19/20 flights)",
               f"{twin['surprise_collisions']} surprise hits ({twin['hits_out_of_view']} out of view), "
               f"{twin['timeouts']} timeouts; {twin_s:.0f} s for 100",
               "tello-npe bench flight twin --model models/npe.onnx --seeds 400 --surprise 2"),
    ]


def _round(v, digits):
    return None if v is None else round(v, digits)


TABLE = {"env": _figures_env, "render": _figures_render, "update": _figures_update, "dqn": _figures_dqn,
         "mocap": _figures_mocap,
         "tello": _figures_tello, "flight": _figures_flight}
"""The table's benchmarks, in the order they run (the flights last: they take the longest)."""


def figures_in_child(name: str, timeout: float = 900.0) -> tuple[list[Figure], str | None]:
    """Run one table entry in a fresh process: (its figures, None) or ([], what went wrong)."""
    root = Path(__file__).resolve().parents[1]
    try:
        p = subprocess.run([sys.executable, "-m", "tello_npe.bench", name], cwd=root, capture_output=True,
                           text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return [], f"no answer within {timeout:g} s"
    for line in reversed(p.stdout.splitlines()):
        if line.startswith("["):
            return [Figure(**row) for row in json.loads(line)], None
    last = (p.stderr.strip().splitlines() or ["no output"])[-1]
    return [], f"exit {p.returncode}: {last}"


def _cell(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and v >= 100:
        return f"{v:,.0f}"
    return f"{v:g}" if isinstance(v, float) else f"{v:,}" if isinstance(v, int) else str(v)


def format_table(figures: list[Figure], markdown: bool = False) -> str:
    """The rows as a plain-text table (or a Markdown one)."""
    header = ("figure", "median", "p99", "unit", "target", "compared with")
    rows = [(f.name, _cell(f.median), _cell(f.p99), f.unit, f.target or "-", f.compared or "-") for f in figures]
    if markdown:
        lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    fmt = "  ".join("{:<%d}" % w for w in widths)
    return "\n".join([fmt.format(*header), fmt.format(*("-" * w for w in widths))] + [fmt.format(*r) for r in rows])


def run_table(names: list[str], json_path: str | None = None) -> int:
    figures, problems = [], []
    for name in names:
        t = time.monotonic()
        print(f"bench {name} ...", file=sys.stderr, flush=True)
        got, problem = figures_in_child(name)
        figures += got
        if problem:
            problems.append(f"{name}: {problem}")
        print(f"bench {name}: {time.monotonic() - t:.0f} s", file=sys.stderr, flush=True)
    print(format_table(figures))
    for p in problems:
        print(f"not measured: {p}")
    if json_path:
        Path(json_path).write_text(json.dumps([dataclasses.asdict(f) for f in figures], indent=1) + "\n")
    return 1 if problems else 0


def run(args: argparse.Namespace) -> int:
    if args.what is None:
        names = list(TABLE)
        if args.only:
            names = [n.strip() for n in args.only.split(",") if n.strip()]
            unknown = [n for n in names if n not in TABLE]
            if unknown:
                print(f"tello-npe bench: --only: no benchmark {', '.join(unknown)} (there are: {', '.join(TABLE)})",
                      file=sys.stderr)
                return 2
        return run_table(names, args.json)
    if args.what in ("env", "render"):
        o = _own_options(args.rest)
        if args.what == "env":
            bench_env(o.arena, o.image_size, o.frame_stack, o.steps, o.repeats)
        else:
            bench_render(o.arena)
        return 0
    module, function = EXTERNAL[args.what]
    try:
        entry = getattr(importlib.import_module(module), function)
    except (ModuleNotFoundError, AttributeError) as e:
        print(f"tello-npe bench: benchmark '{args.what}' is not available here: {e}", file=sys.stderr)
        return 2
    return int(entry(args.rest) or 0)


def _child(name: str) -> int:
    """One table entry, its rows printed as one JSON line (the parent reads the last such line)."""
    rows = TABLE[name]()
    print(json.dumps([dataclasses.asdict(f) for f in rows]), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(_child(sys.argv[1]))
