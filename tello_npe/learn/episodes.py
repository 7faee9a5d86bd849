"""Running greedy episodes and the layout seeds of training, validation and evaluation (no torch).

Layout seeds never overlap between the three uses (seed < 50 for training):

- training episode e of `--seed S`: S * 100,000 + e
- validation during training: 5,000,000 + i
- `tello-npe eval --seed S`, episode i: 10,000,000 + S * 10,000 + i
"""

from __future__ import annotations

import math

import numpy as np

TRAIN_SEED_STRIDE = 100_000
VALIDATION_SEED_BASE = 5_000_000
EVAL_SEED_BASE = 10_000_000


def train_layout_seed(seed: int, episode: int) -> int:
    return seed * TRAIN_SEED_STRIDE + episode


def reset_training_episode(envs: dict, arenas: list[str], seed: int, episode: int):
    """Episode `episode` of a run: arena `arenas[episode % len(arenas)]` reset to its training layout.
    (arena, env, observation, info)."""
    arena = arenas[episode % len(arenas)]
    env = envs[arena]
    obs, info = env.reset(seed=train_layout_seed(seed, episode))
    return arena, env, obs, info


def eval_seeds(seed: int, episodes: int) -> list[int]:
    return [EVAL_SEED_BASE + seed * 10_000 + i for i in range(episodes)]


def run_episodes(act, env, seeds, use_teacher: bool = False, layouts: dict | None = None) -> list[dict]:
    """Greedy episodes on the given layout seeds; `act(image, goal) -> (fwd, lat)`. `layouts` (seed -> Layout)
    gives a seed's layout instead of the env's draw (the seed still seeds the episode's world)."""
    results = []
    for seed in seeds:
        obs, info = env.reset(seed=int(seed)) if layouts is None else \
            env.reset(seed=int(seed), options={"layout": layouts[seed]})
        min_clear = float(info.get("clearance", math.inf))
        while True:
            action = np.asarray(info["teacher_action"]) if use_teacher else act(obs["image"], obs["goal"])
            obs, _, terminated, truncated, info = env.step(np.asarray(action, dtype=np.int64))
            min_clear = min(min_clear, float(info.get("clearance", math.inf)))
            if terminated or truncated:
                break
        outcome = info.get("outcome") or ("timeout" if truncated else "unknown")
        results.append({"seed": int(seed), "outcome": outcome, "steps": int(info.get("steps", 0)),
                        "path_length": float(info.get("path_length", float("nan"))),
                        "energy": float(info.get("energy", float("nan"))), "min_clearance": min_clear,
                        "kept_out_steps": int(info.get("kept_out_steps", 0))})
        if "hit" in info:  # a collision (an obstacle or a wall): where it was (sim/envs.py, hit_report)
            results[-1]["hit"] = info["hit"]
    return results
