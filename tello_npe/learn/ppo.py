"""`tello-npe train --method ppo`: the search-and-rescue seed's PPO baseline in the twin (REFERENCE.md §2).

Stable-Baselines3 PPO on `sim.ppo_env.PPOEnv`: the seed's laser observation (scan, odometry, distance and
bearing to the target) through an MLP (`MlpPolicy`), or our camera observation (image stack and goal vector)
through the D3QN's own conv encoder and goal layer (`MultiInputPolicy` with `CameraGoalExtractor`), and one of
the seed's three rewards (simple, risk-seeker, heuristic; the formulas are in sim/ppo_env.py). No teacher.

Per rollout (each `ppo_rollout_steps` environment steps, then `ppo_epochs` passes in minibatches of
`batch_size`), the seed's training diagnostics go to ppo.csv: approx_kl, clip_fraction, value_loss,
explained_variance, entropy_loss, policy_gradient_loss and loss (Stable-Baselines3's, of the update after that
rollout), with the success, collision and timeout rates and the mean return of the episodes that ended in the
rollout; ppo.png plots them as the seed reports them (KL divergence, clip fraction and training loss, explained
variance and entropy loss) with the success rate.

A run directory holds run.json (method, arena, seed, command, recipe, settings, environment, progress:
episodes, env_steps, wall_seconds, iterations, steps_per_second; the final evaluation), ppo.csv, ppo.png,
policy.zip (the final model, `stable_baselines3.PPO.load`), best.zip (the best greedy validation, with
eval_every) and train.log when started with nohup. Episode e trains on layout seed `seed * 100,000 + e` and
arena e modulo the arenas, validation uses seeds from 5,000,000, and the final evaluation is `tello-npe
eval`'s layouts (`episodes.eval_seeds`, 400-step limit, nominal world): `eval_episodes` per arena, printed as
eval's table. `python -m tello_npe.learn.ppo RUN` evaluates a run again (`--episodes 100` as eval does).

PPO runs do not resume, and `tello-npe export` does not take them (no ONNX of a PPO policy yet).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import sys
import time
from collections import deque
from functools import partial
from pathlib import Path

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from tello_npe.learn.episodes import VALIDATION_SEED_BASE, eval_seeds, train_layout_seed
from tello_npe.learn.evaluate import EVAL_MAX_STEPS, _json_safe, format_table, summarise
from tello_npe.learn.train import Settings, from_record, make_env, seed_everything

DIAGNOSTICS = ("approx_kl", "clip_fraction", "value_loss", "explained_variance", "entropy_loss",
               "policy_gradient_loss", "loss")
"""Stable-Baselines3's train/* values logged per rollout (the seed's diagnostics, and the total loss)."""

CSV_FIELDS = ["iteration", "env_steps", "episodes", "wall_seconds", "steps_per_second", "rollout_episodes",
              "success_rate", "collision_rate", "timeout_rate", "mean_return", "mean_length", "success_recent",
              *DIAGNOSTICS, "clip_range", "validation_success"]


# -- the environment --------------------------------------------------------------------------


def laser_params(s: Settings):
    from sim.laser import LaserParams

    return LaserParams(rays=s.laser_rays, fov_deg=s.laser_fov_deg, max_range=s.laser_range,
                       noise_std=s.laser_noise_std)


def make_ppo_env(s: Settings, arenas: list[str] | None = None, max_steps: int | None = None,
                 layout_seeds: bool = False, randomization: str | None = None):
    """PPOEnv over the arenas (default: the settings'), in turn; `layout_seeds`: the training's layout seeds
    (episode e: train_layout_seed(seed, e)), else the seed each reset is given. `randomization` replaces the
    settings' world."""
    from sim.ppo_env import PPOEnv

    if randomization is not None:
        s = dataclasses.replace(s, randomization=randomization)
    camera = s.observation == "camera"
    envs = [make_env(a, s, max_steps, render_frames=camera) for a in (arenas or s.arenas())]
    seeds = partial(train_layout_seed, s.seed) if layout_seeds else None
    return PPOEnv(envs, observation=s.observation, reward=s.ppo_reward, laser=laser_params(s), layout_seed=seeds)


def env_record(env, s: Settings) -> dict:
    """What run.json says of the environment: observation, reward, actions, timing, scan."""
    from sim.ppo_env import ODOMETRY, HeuristicReward
    from tello_npe import actions, observation

    space = env.observation_space
    shape = {k: list(v.shape) for k, v in space.spaces.items()} if hasattr(space, "spaces") else list(space.shape)
    out = {
        "observation": s.observation, "observation_shape": shape, "reward": s.ppo_reward,
        "action_levels": list(actions.LEVELS), "max_speed": s.max_speed, "step_seconds": s.step_seconds,
        "max_steps": s.max_steps, "distance_scale": float(getattr(env.envs[0], "distance_scale",
                                                                  observation.DEFAULT_DISTANCE_SCALE)),
        "world": s.randomization,
    }
    if s.observation == "laser":
        out["laser"] = dataclasses.asdict(env.laser)
        out["odometry"] = list(ODOMETRY)
    else:
        out["frame_spacing"] = s.frame_spacing
    if s.ppo_reward == "heuristic":
        out["heuristic"] = dataclasses.asdict(HeuristicReward())
    return out


# -- the policy -------------------------------------------------------------------------------


class CameraGoalExtractor(BaseFeaturesExtractor):
    """The D3QN's two inputs (tello_npe.learn.network): the frame stack through the settings' conv layers, the
    goal vector through one dense layer, concatenated. SB3 has already scaled the uint8 image to 0..1."""

    def __init__(self, observation_space, conv_channels=(32, 64), conv_kernels=(8, 5), conv_strides=(4, 2),
                 goal_hidden: int = 64):
        image = observation_space.spaces["image"]
        layers, channels = [], image.shape[0]
        for out, k, stride in zip(conv_channels, conv_kernels, conv_strides):
            layers += [torch.nn.Conv2d(channels, out, k, stride), torch.nn.ReLU()]
            channels = out
        encoder = torch.nn.Sequential(*layers, torch.nn.Flatten())
        with torch.no_grad():
            flat = int(encoder(torch.zeros(1, *image.shape)).shape[1])
        super().__init__(observation_space, features_dim=flat + goal_hidden)
        self.encoder = encoder  # its weights turn channels-last once SB3 has initialised them (`_channels_last`)
        goal_dim = observation_space.spaces["goal"].shape[0]
        self.goal = torch.nn.Sequential(torch.nn.Linear(goal_dim, goal_hidden), torch.nn.ReLU())

    def forward(self, observations) -> torch.Tensor:
        image = observations["image"].contiguous(memory_format=torch.channels_last)
        return torch.cat([self.encoder(image), self.goal(observations["goal"])], dim=1)


def _ints(text: str) -> list[int]:
    return [int(v) for v in str(text).split(",") if v.strip()]


def make_model(s: Settings, env) -> PPO:
    """The PPO learner of the settings: MlpPolicy on the laser vector, MultiInputPolicy on the camera."""
    hidden = _ints(s.hidden)
    policy_kwargs: dict = {"net_arch": {"pi": hidden, "vf": hidden}}
    if s.observation == "camera":
        policy = "MultiInputPolicy"
        policy_kwargs.update(features_extractor_class=CameraGoalExtractor, features_extractor_kwargs={
            "conv_channels": _ints(s.conv_channels), "conv_kernels": _ints(s.conv_kernels),
            "conv_strides": _ints(s.conv_strides), "goal_hidden": s.goal_hidden})
    else:
        policy = "MlpPolicy"
    return _channels_last(_DiagnosticPPO(policy, env, learning_rate=s.learning_rate, n_steps=s.ppo_rollout_steps,
                          batch_size=s.batch_size, n_epochs=s.ppo_epochs, gamma=s.gamma, gae_lambda=s.ppo_gae_lambda,
                          clip_range=s.ppo_clip_range, ent_coef=s.ppo_ent_coef, vf_coef=0.5,
                          max_grad_norm=s.max_grad_norm if s.max_grad_norm > 0 else math.inf,
                          policy_kwargs=policy_kwargs, seed=s.seed, device="cpu", verbose=0))


def _channels_last(model):
    """The camera encoder's weights channels-last (its inputs are): a third off an update on this CPU (oneDNN),
    as the D3QN's Learner does. In place: the optimiser keeps the same parameters."""
    for extractor in {id(e): e for e in (model.policy.features_extractor, model.policy.pi_features_extractor,
                                         model.policy.vf_features_extractor) if e is not None}.values():
        if isinstance(extractor, CameraGoalExtractor):
            extractor.encoder.to(memory_format=torch.channels_last)
    return model


class _DiagnosticPPO(PPO):
    """PPO that hands each update round's train/* values to `after_update` (set by the training)."""

    after_update = None

    def train(self) -> None:
        super().train()
        if self.after_update is not None:
            values = {k.split("/", 1)[1]: v for k, v in self.logger.name_to_value.items() if k.startswith("train/")}
            self.after_update(values)


class _Episodes(BaseCallback):
    """Collects the outcome, return and length of every episode that ends; stops the run at its limits."""

    def __init__(self, stop):
        super().__init__()
        self.ended: list[dict] = []
        self.stop = stop

    def _on_step(self) -> bool:
        for done, info in zip(self.locals["dones"], self.locals["infos"]):
            if done:
                ep = info.get("episode", {})
                self.ended.append({"outcome": info.get("outcome") or "timeout", "return": float(ep.get("r", math.nan)),
                                   "length": int(ep.get("l", info.get("steps", 0)))})
        return not self.stop()


# -- episodes ---------------------------------------------------------------------------------


def run_ppo_episodes(model, env, seeds, deterministic: bool = True) -> list[dict]:
    """Episodes of a PPO policy on the given layout seeds, as `episodes.run_episodes` reports them (plus the
    return)."""
    results = []
    for seed in seeds:
        obs, info = env.reset(seed=int(seed))
        min_clear = float(info.get("clearance", math.inf))
        ret = 0.0
        while True:
            action, _ = model.predict(obs, deterministic=deterministic)
            obs, reward, terminated, truncated, info = env.step(np.asarray(action, dtype=np.int64))
            ret += float(reward)
            min_clear = min(min_clear, float(info.get("clearance", math.inf)))
            if terminated or truncated:
                break
        results.append({"seed": int(seed), "outcome": info.get("outcome") or "timeout",
                        "steps": int(info.get("steps", 0)), "path_length": float(info.get("path_length", math.nan)),
                        "energy": float(info.get("energy", math.nan)), "min_clearance": min_clear, "return": ret})
    return results


def evaluate_ppo(model, s: Settings, arenas: list[str] | None = None, episodes: int = 100, seed: int = 0,
                 world: str = "nominal", max_steps: int = EVAL_MAX_STEPS) -> list[tuple[str, dict]]:
    """The policy on `tello-npe eval`'s layouts (eval_seeds(seed, episodes), per arena), in `world`: (arena,
    summary) rows for `evaluate.format_table`."""
    rows = []
    for arena in dict.fromkeys(arenas or s.arenas()):  # each arena once (a recipe may list one twice)
        env = make_ppo_env(s, [arena], max_steps=max_steps, randomization=world)
        try:
            results = run_ppo_episodes(model, env, eval_seeds(seed, episodes))
        finally:
            env.close()
        summary = summarise(results)
        summary.update({"arena": arena, "seed": seed, "max_steps": max_steps, "world": world,
                        "mean_return": float(np.mean([r["return"] for r in results]))})
        rows.append((Path(arena).stem if arena.endswith(".toml") else arena, summary))
    return rows


# -- the plot ---------------------------------------------------------------------------------


def plot_diagnostics(csv_path: Path, png_path: Path, title: str | None = None) -> None:
    """The seed's figures from ppo.csv: KL divergence, clip fraction, value and training loss, explained variance,
    entropy loss, policy-gradient loss and the success rate, against environment steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return

    def col(name):
        return np.array([float(r[name]) if r[name] not in ("", "nan") else np.nan for r in rows])

    x = col("env_steps")
    panels = [("approx_kl", "approximate KL divergence", False), ("clip_fraction", "clip fraction", False),
              ("value_loss", "value loss", True), ("loss", "training loss", False),
              ("explained_variance", "explained variance", False), ("entropy_loss", "entropy loss", False),
              ("policy_gradient_loss", "policy-gradient loss", False)]
    fig, axes = plt.subplots(2, 4, figsize=(16, 7))
    for ax, (name, label, log) in zip(axes.flat, panels):
        y = col(name)
        ax.plot(x, y, ".-", ms=3)
        if log and np.nanmin(np.abs(y), initial=np.inf) > 0 and np.isfinite(y).any():
            ax.set_yscale("log")
        ax.set_title(label)
    ax = axes.flat[-1]
    ax.plot(x, col("success_rate"), ".", ms=4, label="success (episodes of the rollout)")
    ax.plot(x, col("success_recent"), "-", label="success (recent episodes)")
    ax.plot(x, col("collision_rate"), ".", ms=4, label="collision")
    val = col("validation_success")
    if np.isfinite(val).any():
        ax.plot(x[np.isfinite(val)], val[np.isfinite(val)], "o-", label="greedy validation success")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=7)
    ax.set_title("episodes")
    for a in axes.flat:
        a.set_xlabel("environment steps")
    fig.suptitle(title or csv_path.parent.name)
    fig.tight_layout()
    fig.savefig(png_path, dpi=80)
    plt.close(fig)


# -- training ---------------------------------------------------------------------------------


def _mean(values) -> float:
    return float(np.mean(values)) if len(values) else math.nan


def train_ppo(s: Settings, out: Path, command: str, quiet: bool = False, config: dict | None = None) -> dict:
    """Train PPO; returns the record (also out/run.json)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(max(1, s.threads))
    import cv2

    cv2.setNumThreads(max(1, s.threads))
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass
    seed_everything(s.seed)
    # SB3 builds a Categorical per step and per minibatch; checking its arguments each time was 0.15 ms a step
    validate = torch.distributions.Distribution._validate_args
    torch.distributions.Distribution.set_default_validate_args(False)
    try:
        return _train_ppo(s, out, command, quiet, config)
    finally:
        torch.distributions.Distribution.set_default_validate_args(validate)


def _train_ppo(s: Settings, out: Path, command: str, quiet: bool, config: dict | None) -> dict:
    import stable_baselines3

    env = make_ppo_env(s, layout_seeds=True)
    model = make_model(s, env)
    validation_env = make_ppo_env(s, list(dict.fromkeys(s.arenas()))) if s.eval_every else None  # each arena once

    record = {"method": "ppo", "arena": s.arena, "seed": s.seed, "command": command, "config": config,
              "settings": dataclasses.asdict(s), "env": env_record(env, s), "torch": torch.__version__,
              "stable_baselines3": stable_baselines3.__version__}
    state = {"episodes": 0, "env_steps": 0, "wall_seconds": 0.0, "cpu_seconds": 0.0, "iterations": 0, "updates": 0,
             "steps_per_second": 0.0, "best_validation": -1.0}
    t_start, cpu_start = time.monotonic(), time.process_time()  # CPU time: what the steps cost on a shared machine

    def write_record(status: str) -> None:
        record["status"] = status
        record["progress"] = dict(state)
        (out / "run.json").write_text(json.dumps(_json_safe(record), indent=2) + "\n")

    stop_reason = {"why": "done"}

    def stop() -> bool:
        if state["episodes"] + len(episodes.ended) >= s.episodes:
            return True
        if s.max_minutes > 0 and time.monotonic() - t_start > 60 * s.max_minutes:
            stop_reason["why"] = "time limit"
            return True
        return False

    episodes = _Episodes(stop)
    recent: deque = deque(maxlen=s.success_window)
    csv_path = out / "ppo.csv"
    csv_file = open(csv_path, "w", newline="")
    writer = csv.DictWriter(csv_file, CSV_FIELDS)
    writer.writeheader()
    clock = {"log": time.monotonic(), "steps_at_log": 0, "rollout": time.monotonic(), "steps_at_rollout": 0,
             "next_validation": s.eval_every}

    def after_update(values: dict) -> None:
        now = time.monotonic()
        ended, episodes.ended = episodes.ended, []
        state["iterations"] += 1
        state["env_steps"] = int(model.num_timesteps)
        state["episodes"] += len(ended)
        state["updates"] = int(values.get("n_updates", state["updates"]))
        state["wall_seconds"] = now - t_start
        state["cpu_seconds"] = time.process_time() - cpu_start
        rate = (state["env_steps"] - clock["steps_at_rollout"]) / max(now - clock["rollout"], 1e-9)  # and update
        outcomes = [e["outcome"] for e in ended]
        recent.extend(o == "success" for o in outcomes)
        n = len(outcomes)
        row = {"iteration": state["iterations"], "env_steps": state["env_steps"], "episodes": state["episodes"],
               "wall_seconds": round(state["wall_seconds"], 2), "steps_per_second": round(rate, 1),
               "rollout_episodes": n,
               "success_rate": round(outcomes.count("success") / n, 4) if n else "",
               "collision_rate": round(sum(o in ("collision", "out_of_bounds") for o in outcomes) / n, 4) if n else "",
               "timeout_rate": round(outcomes.count("timeout") / n, 4) if n else "",
               "mean_return": f"{_mean([e['return'] for e in ended]):.6g}" if n else "",
               "mean_length": round(_mean([e["length"] for e in ended]), 2) if n else "",
               "success_recent": round(float(np.mean(recent)), 4) if recent else "",
               "validation_success": ""}
        for key in (*DIAGNOSTICS, "clip_range"):
            value = values.get(key, math.nan)
            row[key] = f"{float(value):.6g}"
        if validation_env is not None and state["episodes"] >= clock["next_validation"]:
            while clock["next_validation"] <= state["episodes"]:
                clock["next_validation"] += s.eval_every
            seeds = [VALIDATION_SEED_BASE + i for i in range(s.eval_episodes)]
            results = []
            for k in range(len(validation_env.envs)):  # every arena on the same layout seeds, as train.validate
                for seed in seeds:
                    validation_env.episodes = k  # PPOEnv flies arena `episodes % arenas` next
                    results += run_ppo_episodes(model, validation_env, [seed])
            val = float(np.mean([r["outcome"] == "success" for r in results]))
            row["validation_success"] = round(val, 4)
            if val >= state["best_validation"]:
                state["best_validation"] = val
                model.save(out / "best.zip", exclude=["after_update"])
            if not quiet:
                print(f"validation after {state['episodes']} episodes: success {val:.2f}", flush=True)
        writer.writerow(row)
        csv_file.flush()
        if now - clock["log"] >= s.log_every and not quiet:
            total = (state["env_steps"] - clock["steps_at_log"]) / max(now - clock["log"], 1e-9)
            clock["log"], clock["steps_at_log"] = now, state["env_steps"]
            sr = np.mean(recent) if recent else float("nan")
            print(f"ppo {s.observation}/{s.ppo_reward} | it {state['iterations']} | {state['episodes']} episodes | "
                  f"success({len(recent)}) {sr:.2f} | kl {row['approx_kl']} | clip {row['clip_fraction']} | "
                  f"value loss {row['value_loss']} | expl var {row['explained_variance']} | {total:.0f} steps/s | "
                  f"{state['env_steps']} steps | {state['wall_seconds'] / 60:.1f} min", flush=True)
        write_record("training")
        clock["rollout"], clock["steps_at_rollout"] = time.monotonic(), state["env_steps"]  # validation excluded

    model.after_update = after_update
    write_record("training")
    try:
        model.learn(total_timesteps=10**12, callback=episodes)
    except KeyboardInterrupt:
        stop_reason["why"] = "interrupted"
    finally:
        csv_file.close()
    state["env_steps"] = int(model.num_timesteps)
    state["episodes"] += len(episodes.ended)
    state["wall_seconds"] = time.monotonic() - t_start
    state["cpu_seconds"] = time.process_time() - cpu_start
    state["steps_per_second"] = state["env_steps"] / max(state["wall_seconds"], 1e-9)
    model.after_update = None
    model.save(out / "policy.zip")
    write_record("finished" if stop_reason["why"] == "done" else f"stopped ({stop_reason['why']})")
    plot_diagnostics(csv_path, out / "ppo.png", f"{out.name}: PPO, {s.observation}, {s.ppo_reward} reward")
    env.close()
    if validation_env is not None:
        validation_env.close()
    if not quiet:
        print(f"finished: {state['episodes']} episodes, {state['env_steps']} steps, {state['iterations']} rollouts "
              f"in {state['wall_seconds'] / 60:.1f} min ({state['steps_per_second']:.0f} steps/s, "
              f"{state['env_steps'] / max(state['cpu_seconds'], 1e-9):.0f} per CPU second, "
              f"{stop_reason['why']}); wrote {out}/policy.zip", flush=True)
    if stop_reason["why"] != "interrupted":
        rows = evaluate_ppo(model, s, episodes=s.eval_episodes, seed=0)
        record["evaluation"] = {name: summary for name, summary in rows}
        write_record(record["status"])
        if not quiet:
            print(f"{out}/policy.zip on tello-npe eval's layouts: {s.eval_episodes} episodes per arena, seed 0, "
                  f"limit {EVAL_MAX_STEPS} steps, nominal world")
            print(format_table(rows))
    return record


# -- evaluating a run again -------------------------------------------------------------------


def load_run(run_dir: Path, weights: str = "policy.zip"):
    """A PPO run's settings and model."""
    record = json.loads((Path(run_dir) / "run.json").read_text())
    if record.get("method") != "ppo":
        raise ValueError(f"{run_dir}: method {record.get('method')!r}, not a PPO run (tello-npe eval takes those)")
    s = from_record(record["settings"], str(Path(run_dir) / "run.json"))
    return s, _channels_last(PPO.load(Path(run_dir) / weights, device="cpu"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tello_npe.learn.ppo",
                                     description="a PPO run's policy on tello-npe eval's layouts")
    parser.add_argument("run", help="the run directory (runs/NAME)")
    parser.add_argument("--weights", default="policy.zip", help="policy.zip (final) or best.zip")
    parser.add_argument("--arena", default=None, help="arena(s), comma-separated (default: the run's)")
    parser.add_argument("--episodes", type=int, default=100, help="episodes (layouts) per arena")
    parser.add_argument("--seed", type=int, default=0, help="evaluation seed (tello-npe eval's layouts)")
    parser.add_argument("--world", choices=["nominal", "training", "stress"], default="nominal")
    parser.add_argument("--max-steps", type=int, default=EVAL_MAX_STEPS)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    try:
        s, model = load_run(Path(args.run), args.weights)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    arenas = [a.strip() for a in args.arena.split(",") if a.strip()] if args.arena else None
    rows = evaluate_ppo(model, s, arenas, args.episodes, args.seed, args.world, args.max_steps)
    if args.json:
        print(json.dumps(_json_safe({name: summary for name, summary in rows}), indent=2))
    else:
        print(f"{args.run}/{args.weights} (PPO, {s.observation}, {s.ppo_reward}): {args.episodes} episodes per "
              f"arena, seed {args.seed}, limit {args.max_steps} steps, {args.world} world")
        print(format_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
