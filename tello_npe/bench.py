"""`tello-npe bench WHAT`: the speed benchmarks, each printing its figures.

  env    environment steps per second with the camera on (twin + render + teacher), one process
  render twin render time per frame at several sizes
Other parts bring their own benchmark commands (listed by `tello-npe bench --help`).
"""

from __future__ import annotations

import argparse
import importlib
import statistics
import time

# name -> (module, function taking argv list), for benchmarks that live beside their code
EXTERNAL = {
    "mocap": ("mocap.bench", "main"),
    "tello": ("sim.bench_tello", "main"),
    "flight": ("tello_npe.flight.benchmark", "main"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("what", choices=["env", "render", *EXTERNAL], help="which benchmark")
    parser.add_argument("rest", nargs=argparse.REMAINDER,
                        help="the benchmark's own options (env/render: --arena, --image-size, --frame-stack, "
                             "--steps, --repeats; others: see `tello-npe bench WHAT --help`)")


def _own_options(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="tello-npe bench env|render")
    p.add_argument("--arena", default="simple")
    p.add_argument("--image-size", type=int, default=84)
    p.add_argument("--frame-stack", type=int, default=4)
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--repeats", type=int, default=3)
    return p.parse_args(argv)


def bench_env(arena: str, image_size: int, frame_stack: int, steps: int, repeats: int) -> float:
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
    print(f"env {arena} {image_size}x{image_size} RGB x{frame_stack}: median {median:,.0f} steps/s, "
          f"best {best:,.0f} (repeats {repeats} x {steps} steps, resets included: {episodes}; "
          f"random actions, teacher action computed every step)")
    return median


def bench_render(arena: str) -> None:
    from tello_npe.arena import load_arena
    from sim.twin import Twin

    with Twin(load_arena(arena), seed=0) as twin:
        twin.reset(flying=True)
        for w, h in ((64, 64), (84, 84), (112, 112), (224, 224), (320, 240), (960, 720)):
            n = 200 if w * h < 100_000 else 20
            twin.render(w, h)
            start = time.perf_counter()
            for _ in range(n):
                twin.render(w, h)
            print(f"render {arena} {w}x{h}: {(time.perf_counter() - start) / n * 1e3:.2f} ms")


def run(args: argparse.Namespace) -> int:
    if args.what in ("env", "render"):
        o = _own_options(args.rest)
        if args.what == "env":
            bench_env(o.arena, o.image_size, o.frame_stack, o.steps, o.repeats)
        else:
            bench_render(o.arena)
    else:
        module, function = EXTERNAL[args.what]
        try:
            entry = getattr(importlib.import_module(module), function)
        except (ModuleNotFoundError, AttributeError) as e:
            print(f"benchmark '{args.what}' is not available: {e}")
            return 2
        return int(entry(args.rest) or 0)
    return 0
