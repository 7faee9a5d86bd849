"""`tello-npe export runs/NAME --out models/NAME.onnx`: the ONNX graph and its JSON card.

The graph takes `image` (uint8, (batch, stack*3, S, S), scaled to [0, 1]
inside) and `goal` (float32, (batch, 2): distance and bearing features; a
run of an older version that stacked them has 2 x the card's
goal_features.stack) and outputs `q_forward` and `q_lateral` (float32,
(batch, 5)). The card beside it (models/NAME.json)
says everything the flight needs to feed it and to trust it; see
`tello_npe.policy.runtime` for the checks made when it is loaded.

Several runs (or several weights of one run, `RUN:WEIGHTS`) export as one
ensemble graph with the same inputs and outputs: each head's Q-values are
the mean of the members'. The members must see the same observation and
fly the same action levels; the card lists each member's training.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import shlex
import shutil
import sys
import warnings
from pathlib import Path

import torch

from tello_npe.learn.mirror import MirroredQ
from tello_npe.learn.network import NetworkConfig, QNetwork
from tello_npe.policy.runtime import CARD_FORMAT, HEAD_NAMES, DecisionRule, Policy, card_path_for, sha256_file

INPUT_NAMES = ("image", "goal")
OUTPUT_NAMES = tuple(f"q_{h}" for h in HEAD_NAMES)
OPSET = 17


def load_run(run_dir: str | Path, weights: str = "policy.pt") -> tuple[dict, QNetwork]:
    """The run's record (run.json) and its network with the chosen weights loaded (weights_only, no pickle)."""
    run_dir = Path(run_dir)
    record_path = run_dir / "run.json"
    if not record_path.exists():
        raise FileNotFoundError(f"{record_path}: not a training run (no run.json)")
    record = json.loads(record_path.read_text())
    net = QNetwork(NetworkConfig.from_dict(record["network"]))
    path = run_dir / weights
    if not path.exists() and weights == "policy.pt":
        path = run_dir / "checkpoint.pt"  # a run still training: its latest checkpoint
    if not path.exists():
        raise FileNotFoundError(f"{path}: no weights in run {run_dir}")
    state = torch.load(path, map_location="cpu", weights_only=True)
    state = state["online"] if "online" in state else state
    # an older run's training-only depth head (network.LEGACY_KEYS) is not part of the graph
    net.load_state_dict({k: v for k, v in state.items() if not k.startswith("aux_head.")})
    net.eval()
    return record, net


class EnsembleQ(torch.nn.Module):
    """Members' Q-values averaged per head: one graph, the inputs and outputs of a single network."""

    def __init__(self, members: list[QNetwork]):
        super().__init__()
        self.members = torch.nn.ModuleList(members)
        self.config = members[0].config

    def forward(self, image: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, ...]:
        outs = [m(image, goal) for m in self.members]
        return tuple(torch.stack([o[h] for o in outs]).mean(dim=0) for h in range(len(outs[0])))


MEMBERS_MUST_AGREE = ("action_levels", "max_speed", "step_seconds", "frame_spacing", "goal_features")
"""What the runs of an ensemble must share besides the network's inputs and outputs: what it sees and flies."""


def parse_member(spec: str, default_weights: str) -> tuple[str, str]:
    """'runs/NAME' or 'runs/NAME:WEIGHTS' -> (run directory, weights file)."""
    run_dir, sep, weights = str(spec).rpartition(":")
    if not sep or "/" in weights or not weights.endswith(".pt"):
        return str(spec), default_weights
    return run_dir, weights


def load_members(specs: list[str], default_weights: str) -> list[tuple[str, str, dict, QNetwork]]:
    """Each member's (run dir, weights, record, network); refuses members that see or fly differently."""
    members = []
    for spec in specs:
        run_dir, weights = parse_member(spec, default_weights)
        record, net = load_run(run_dir, weights)
        members.append((run_dir, weights, record, net))
    first_dir, _, first, first_net = members[0]
    for run_dir, _, record, net in members[1:]:
        for key in ("image_size", "frame_stack", "goal_dim", "n_levels", "n_heads"):
            a, b = getattr(first_net.config, key), getattr(net.config, key)
            if a != b:
                raise ValueError(f"{run_dir}/run.json: network.{key} is {b}, {first_dir} has {a}: "
                                 "the members of an ensemble must take the same inputs")
        for key in MEMBERS_MUST_AGREE:
            if first["env"].get(key) != record["env"].get(key):
                raise ValueError(f"{run_dir}/run.json: env.{key} is {record['env'].get(key)!r}, {first_dir} has "
                                 f"{first['env'].get(key)!r}: the members of an ensemble must see and fly alike")
    return members


def onnx_bytes(net: torch.nn.Module) -> bytes:
    cfg = net.config
    image = torch.zeros(1, cfg.in_channels, cfg.image_size, cfg.image_size, dtype=torch.uint8)
    goal = torch.zeros(1, cfg.goal_dim, dtype=torch.float32)
    buf = io.BytesIO()
    dynamic = {name: {0: "batch"} for name in INPUT_NAMES + OUTPUT_NAMES}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(net, (image, goal), buf, dynamo=False, input_names=list(INPUT_NAMES),
                          output_names=list(OUTPUT_NAMES), dynamic_axes=dynamic, opset_version=OPSET,
                          do_constant_folding=True)
    return buf.getvalue()


def best_validation_episode(run_dir: Path) -> int | None:
    """The episode after which best.pt was saved: the last maximum of the validation column of curves.csv."""
    path = Path(run_dir) / "curves.csv"
    if not path.exists():
        return None
    best, episode = -1.0, None
    for row in csv.DictReader(open(path)):
        if row.get("validation_success"):
            v = float(row["validation_success"])
            if v >= best:
                best, episode = v, int(row["episode"])
    return episode


def make_card(record: dict, net: QNetwork, onnx_path: Path, sha256: str, weights: str = "policy.pt",
              weights_episode: int | None = None) -> dict:
    cfg = net.config
    env = record["env"]
    return {
        "format": CARD_FORMAT,
        "name": onnx_path.stem,
        "model_file": onnx_path.name,
        "sha256": sha256,
        "inputs": {
            "image": {"name": "image", "shape": [None, cfg.in_channels, cfg.image_size, cfg.image_size],
                      "dtype": "uint8"},
            "goal": {"name": "goal", "shape": [None, cfg.goal_dim], "dtype": "float32"},
        },
        "outputs": {h: {"name": n, "shape": [None, cfg.n_levels], "dtype": "float32"}
                    for h, n in zip(HEAD_NAMES, OUTPUT_NAMES)},
        "image_size": cfg.image_size,
        "frame_stack": cfg.frame_stack,
        "preprocessing": {
            "frames": "RGB camera frames through tello_npe.observation.preprocess_frame(rgb, image_size), "
                      "channels-first, stacked oldest first, frame_interval seconds apart (tello_npe.observation.FrameStack, "
                      "TimedFrameStack); the first frame of an episode fills the stack",
            "dtype": "uint8 0..255; the graph scales to [0, 1] itself",
            "channels": f"{cfg.frame_stack} frames x RGB = {cfg.in_channels}",
            **({"canonical_camera": env["world"]["canonical_camera"],
                "camera": "frames of any other camera are re-projected into canonical_camera by "
                          "tello_npe.observation.CanonicalView(camera.toml's camera, canonical_camera, image_size)"}
               if "canonical_camera" in env.get("world", {}) else {}),
        },
        "action_levels": list(env["action_levels"]),
        "heads": list(HEAD_NAMES),
        "max_speed": env["max_speed"],
        "step_seconds": env["step_seconds"],
        "frame_interval": round(float(env.get("frame_interval", env["step_seconds"])), 6),
        "goal_features": env["goal_features"],
        **({"world": env["world"]} if "world" in env else {}),  # the camera and world ranges it trained in
        "method": record["method"],
        "arena": record["arena"],
        "network": cfg.to_dict(),
        "training": training_entry(record, weights, weights_episode),
        "evaluation": {},
    }


def training_entry(record: dict, weights: str, weights_episode: int | None) -> dict:
    """What the card says of one run's training: its command, seed, length and settings."""
    progress = record.get("progress", {})
    return {
        "command": record["command"],
        **({"config": record["config"]} if record.get("config") else {}),  # the recipe: name, path, overrides
        "seed": record["seed"],
        "episodes": progress.get("episodes"),
        "env_steps": progress.get("env_steps"),
        "grad_steps": progress.get("grad_steps"),
        "wall_seconds": progress.get("wall_seconds"),
        "weights": weights,
        "weights_after_episode": weights_episode,
        "settings": record["settings"],
    }


def episode_of_weights(run_dir: Path, record: dict, weights: str) -> int | None:
    """The episode after which those weights were saved, where the run says (best.pt: curves.csv)."""
    if weights == "best.pt":
        return best_validation_episode(run_dir)
    if weights in ("policy.pt", "checkpoint.pt") or weights.startswith("average-"):
        return record.get("progress", {}).get("episodes")
    return None  # an older run's snapshot: saved at the minute in its name


def export(run_dir: str | Path | list, out: str | Path, weights: str = "policy.pt",
           forward_quantile: float | None = None, command: str | None = None,
           mirror: bool = False) -> tuple[Path, Path]:
    """Write out (ONNX) and its card; check that the runtime loads it and agrees with torch.

    `run_dir` is one run or a list of members (`RUN` or `RUN:WEIGHTS`, see `load_members`): several make an
    ensemble (`EnsembleQ`), whose card lists every member's training under `training.members`; its other
    fields (method, arena, settings, the curves, the world) are the first member's, and where the members
    trained in different worlds, `world.members` lists each one's.
    `forward_quantile` writes the card's `decision`: the forward level read cautiously
    (`runtime.cautious_forward`) at the run's imitation temperature; None: greedy. `command`, the export's
    own command line, goes into the card as `export_command`. `mirror` averages the graph with itself on the
    left-right mirror of its input (`tello_npe.learn.mirror.MirroredQ`); the card says so under `mirror`.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    specs = [run_dir] if isinstance(run_dir, (str, Path)) else list(run_dir)
    members = load_members(specs, weights)
    run_dir, weights, record, net = members[0]
    run_dir = Path(run_dir)
    graph = net if len(members) == 1 else EnsembleQ([m[3] for m in members])
    if mirror:
        graph = MirroredQ(graph)
    blob = onnx_bytes(graph)
    out.write_bytes(blob)
    card_path = card_path_for(out)
    old = {}
    if card_path.exists():
        try:
            old = json.loads(card_path.read_text())
        except json.JSONDecodeError:
            old = {}
    card = make_card(record, net, out, sha256_file(out), weights, episode_of_weights(run_dir, record, weights))
    if command:
        card["export_command"] = command
    if len(members) > 1:
        card["ensemble"] = {"members": len(members),
                            "combine": "the mean of the members' Q-values, per head and level"}
        card["training"]["members"] = [
            dict(training_entry(rec, w, episode_of_weights(Path(d), rec, w)), run=str(d), network=n.config.to_dict())
            for d, w, rec, n in members]
        worlds = [rec["env"].get("world") for _, _, rec, _ in members]
        if "world" in card and any(w != worlds[0] for w in worlds[1:]):
            # trained in different worlds: the camera range is all of theirs (a new dict: the first is one of them)
            card["world"] = {**card["world"], "members": worlds}
    if mirror:
        card["mirror"] = {"combine": "the mean of the Q-values on the observation and on its left-right mirror "
                                     "(image flipped along its width, goal bearing negated, lateral levels "
                                     "reversed back): tello_npe.learn.mirror.MirroredQ"}
    if forward_quantile is not None:
        card["decision"] = DecisionRule.cautious_for(record["settings"], forward_quantile).to_card()
    if old.get("sha256") == card["sha256"] and old.get("decision") == card.get("decision"):
        card["evaluation"] = old.get("evaluation", {})  # same graph: its evaluations still hold
    # the learning curves travel with the model (models/NAME.curves.png / .csv)
    for ext in ("png", "csv"):
        src = Path(run_dir) / f"curves.{ext}"
        if src.exists():
            shutil.copyfile(src, out.with_suffix(f".curves.{ext}"))
            card.setdefault("learning_curves", {})[ext] = out.with_suffix(f".curves.{ext}").name
    card_path.write_text(json.dumps(card, indent=2) + "\n")
    # The exported graph must reproduce torch's Q-values.
    policy = Policy(out)
    g = torch.Generator().manual_seed(0)
    cfg = net.config
    image = torch.randint(0, 256, (4, cfg.in_channels, cfg.image_size, cfg.image_size), dtype=torch.uint8, generator=g)
    goal = torch.randn(4, cfg.goal_dim, generator=g)
    with torch.no_grad():
        expected = [q.numpy() for q in graph(image, goal)]
    got = policy.q_values(image.numpy(), goal.numpy())
    for head, e, o in zip(HEAD_NAMES, expected, got):
        err = float(abs(e - o).max())
        if err > 1e-4 * max(1.0, float(abs(e).max())):
            raise RuntimeError(f"export: ONNX head {head} differs from torch by {err}")
    return out, card_path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", nargs="+",
                        help="training run directory (runs/NAME); several, or RUN:WEIGHTS (runs/NAME:best.pt), "
                             "export one ensemble graph that averages their Q-values")
    parser.add_argument("--out", required=True, help="ONNX file to write (models/NAME.onnx); the card goes beside it")
    parser.add_argument("--weights", default="policy.pt",
                        help="weights file in each run: policy.pt (final), best.pt (best validation), "
                             "checkpoint.pt (latest)")
    parser.add_argument("--forward-quantile", type=float, default=None,
                        help="read the forward level cautiously: the smallest level whose probability softmax(Q / the "
                             "imitation temperature), summed from 'back off' up, reaches this (runtime.cautious_forward); "
                             "default: greedy")
    parser.add_argument("--allow-untrained", action="store_true",
                        help="export a run that made fewer than 1,000 updates (a smoke test's)")
    parser.add_argument("--mirror", action="store_true",
                        help="average the Q-values on each observation and on its left-right mirror "
                             "(tello_npe.learn.mirror.MirroredQ): twice the inference, one network's symmetry used")


MIN_UPDATES = 1000
"""Fewer updates than this and a run's network is close to its random start: export refuses it unless told."""


def untrained_runs(run_dirs) -> list[str]:
    """'RUN: N updates' for each run that made fewer than MIN_UPDATES updates (as its run.json says)."""
    short = []
    for run_dir in run_dirs:
        record_path = Path(str(run_dir).split(":")[0]) / "run.json"
        if not record_path.exists():
            continue  # load_run names the missing record
        updates = json.loads(record_path.read_text()).get("progress", {}).get("grad_steps", 0)
        if updates < MIN_UPDATES:
            short.append(f"{record_path.parent}: {updates} updates")
    return short


def run(args: argparse.Namespace) -> int:
    command = "tello-npe " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ["export"] else None
    short = untrained_runs(args.run_dir)
    if short and not args.allow_untrained:
        print(f"tello-npe export: error: {'; '.join(short)} (fewer than {MIN_UPDATES}): the network is barely "
              "trained; train longer, or --allow-untrained to export it anyway", file=sys.stderr)
        return 2
    try:
        out, card = export(args.run_dir, args.out, args.weights, args.forward_quantile, command, args.mirror)
    except (FileNotFoundError, ValueError) as e:
        print(f"tello-npe export: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out} and {card}")
    return 0
