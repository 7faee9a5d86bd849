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
    "train": ("tello_npe.learn.train", "train a policy in the twin (imitation, NPE-DRL, D3QN, bc, d3qn-lfd, PPO; recipes in tello_npe/configs/train)"),
    "eval": ("tello_npe.learn.evaluate", "evaluate an exported policy (or the APF teacher) in the twin"),
    "export": ("tello_npe.learn.export", "export a training run to ONNX with its model card"),
    "fly": ("tello_npe.flight.fly", "fly the Tello to a goal with the policy (--sim: in the twin)"),
    "guard": ("tello_npe.flight.guard", "land the Tello when the flight process dies or stops sending (fly starts it)"),
    "replay": ("tello_npe.flight.replay", "replay a flight log: what happened, what another policy would do"),
    "calibrate": ("tello_npe.flight.calibrate", "measure the drone's rc scale and response from flight logs"),
    "campaign": ("sim.campaign", "flights under every fault profile, lying model, pose forgery and a killed flight process; one table of how each ended"),
    "compare": ("tello_npe.learn.compare", "train, export and evaluate every method on the same layouts (Ray jobs); "
                "regenerate docs/results.md"),
    "bench": ("tello_npe.bench", "every benchmark in one table (or one benchmark: bench NAME)"),
    "camera": ("tello_npe.camera_cli", "calibrate the drone's camera (writes camera.toml)"),
}


EXTRAS = {"torch": "train", "onnx": "train", "matplotlib": "train", "pybullet": "sim", "gymnasium": "sim",
          "stable_baselines3": "dev", "ray": "dev"}
"""A package a command imports -> the extra of pyproject.toml that brings it."""


class MissingPackage(Exception):
    """A command that needs a package this install lacks (a flight-only install has no torch or PyBullet)."""


def missing_package_message(command: str, error: ModuleNotFoundError) -> str:
    package = (error.name or "").split(".")[0]
    extra = EXTRAS.get(package)
    if extra is None:
        return f"tello-npe {command}: {error}"
    return (f"tello-npe {command} needs {package}, which this install does not have (a flight-only install?): "
            f"it comes with the '{extra}' extra: bash scripts/install.sh (or pip install -e '.[{extra}]')")


def _own_error(e: BaseException) -> bool:
    return type(e).__module__.split(".")[0] in ("tello_npe", "mocap", "sim")


def _import_command(name: str):
    try:
        return importlib.import_module(COMMANDS[name][0])
    except ModuleNotFoundError as e:
        if (e.name or "").split(".")[0] in ("tello_npe", "mocap", "sim"):
            raise
        raise MissingPackage(missing_package_message(name, e)) from None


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
            _import_command(name).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    try:
        parser = build_parser(command)
    except MissingPackage as e:
        print(e, file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(_import_command(args.command).run(args) or 0)
    except MissingPackage as e:
        print(e, file=sys.stderr)
        return 2
    except ModuleNotFoundError as e:  # a package imported inside the command (the twin's PyBullet, ...)
        if (e.name or "").split(".")[0] not in EXTRAS:
            raise
        print(missing_package_message(args.command, e), file=sys.stderr)
        return 2
    except ValueError as e:
        # The project's own error types (ArenaError, ConfigError, ModelCardError, ...) say what the user gave
        # wrong in one line naming the file and key; any other exception is a bug and keeps its traceback.
        if not _own_error(e):
            raise
        print(f"tello-npe {args.command}: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
