"""`tello-npe export runs/NAME --out models/NAME.onnx`: the ONNX graph and its JSON card.

The graph takes `image` (uint8, (batch, stack*3, S, S), scaled to [0, 1]
inside) and `goal` (float32, (batch, 2)) and outputs `q_forward` and
`q_lateral` (float32, (batch, 5)). The card beside it (models/NAME.json)
says everything the flight needs to feed it and to trust it; see
`tello_npe.policy.runtime` for the checks made when it is loaded.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import shutil
import warnings
from pathlib import Path

import torch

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
    net.load_state_dict(state["online"] if "online" in state else state)
    net.eval()
    return record, net


def onnx_bytes(net: QNetwork) -> bytes:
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
        },
        "action_levels": list(env["action_levels"]),
        "heads": list(HEAD_NAMES),
        "max_speed": env["max_speed"],
        "step_seconds": env["step_seconds"],
        "frame_interval": round(float(env.get("frame_interval", env["step_seconds"])), 6),
        "goal_features": env["goal_features"],
        "method": record["method"],
        "arena": record["arena"],
        "network": cfg.to_dict(),
        "training": {
            "command": record["command"],
            "seed": record["seed"],
            "episodes": record.get("progress", {}).get("episodes"),
            "env_steps": record.get("progress", {}).get("env_steps"),
            "grad_steps": record.get("progress", {}).get("grad_steps"),
            "wall_seconds": record.get("progress", {}).get("wall_seconds"),
            "weights": weights,
            "weights_after_episode": weights_episode,
            "settings": record["settings"],
        },
        "evaluation": {},
    }


def export(run_dir: str | Path, out: str | Path, weights: str = "policy.pt",
           forward_quantile: float | None = None) -> tuple[Path, Path]:
    """Write out (ONNX) and its card; check that the runtime loads it and agrees with torch.

    `forward_quantile` writes the card's `decision`: the forward level read cautiously
    (`runtime.cautious_forward`) at the run's imitation temperature; None: greedy.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    record, net = load_run(run_dir, weights)
    blob = onnx_bytes(net)
    out.write_bytes(blob)
    card_path = card_path_for(out)
    old = {}
    if card_path.exists():
        try:
            old = json.loads(card_path.read_text())
        except json.JSONDecodeError:
            old = {}
    episodes = record.get("progress", {}).get("episodes")
    weights_episode = best_validation_episode(Path(run_dir)) if weights == "best.pt" else episodes
    card = make_card(record, net, out, sha256_file(out), weights, weights_episode)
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
        expected = [q.numpy() for q in net(image, goal)]
    got = policy.q_values(image.numpy(), goal.numpy())
    for head, e, o in zip(HEAD_NAMES, expected, got):
        err = float(abs(e - o).max())
        if err > 1e-4 * max(1.0, float(abs(e).max())):
            raise RuntimeError(f"export: ONNX head {head} differs from torch by {err}")
    return out, card_path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", help="training run directory (runs/NAME)")
    parser.add_argument("--out", required=True, help="ONNX file to write (models/NAME.onnx); the card goes beside it")
    parser.add_argument("--weights", default="policy.pt",
                        help="weights file in the run: policy.pt (final), best.pt, or checkpoint.pt (latest)")
    parser.add_argument("--forward-quantile", type=float, default=None,
                        help="read the forward level cautiously: the smallest level whose probability softmax(Q / the "
                             "imitation temperature), summed from 'back off' up, reaches this (runtime.cautious_forward); "
                             "default: greedy")


def run(args: argparse.Namespace) -> int:
    out, card = export(args.run_dir, args.out, args.weights, args.forward_quantile)
    print(f"wrote {out} and {card}")
    return 0
