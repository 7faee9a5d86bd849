"""The `tello-npe` command.

Each subcommand lives in its own module, which is imported only when that
subcommand runs: `tello-npe fly` must never pay for (or depend on) torch or
PyBullet just because `train` exists. A command module provides
`add_arguments(parser)` and `run(args) -> int`.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "arena": ("tello_npe.arena_cli", "show or check an arena (top-down map)"),
    "twin": ("sim.launcher", "run the PyBullet twin with a mock Tello (and simulated Motive)"),
    "bridge": ("mocap.bridge", "bridge OptiTrack NatNet to Zenoh poses"),
    "train": ("tello_npe.learn.train", "train a policy in the twin (imitation of the APF teacher, NPE-DRL or D3QN; recipes in tello_npe/configs/train)"),
    "eval": ("tello_npe.learn.evaluate", "evaluate an exported policy (or the APF teacher) in the twin"),
    "export": ("tello_npe.learn.export", "export a training run to ONNX with its model card"),
    "fly": ("tello_npe.flight.fly", "fly the Tello to a goal with the policy (--sim: in the twin)"),
    "replay": ("tello_npe.flight.replay", "replay a flight log: what happened, what another policy would do"),
    "calibrate": ("tello_npe.flight.calibrate", "measure the drone's rc scale and response from flight logs"),
    "bench": ("tello_npe.bench", "run the speed benchmarks and print their figures"),
    "camera": ("tello_npe.camera_cli", "calibrate the drone's camera (writes camera.toml)"),
}


def _available(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


def build_parser(command: str | None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tello-npe", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        try:
            present = _available(module)
        except ModuleNotFoundError:
            present = False
        if not present:
            continue
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == command:
            importlib.import_module(module).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(command)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    module = importlib.import_module(COMMANDS[args.command][0])
    return int(module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
