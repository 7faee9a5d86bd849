"""`tello-npe bench dqn`: training throughput of our `npe` loop against Stable-Baselines3's DQN, side by side.

    tello-npe bench dqn [--episodes 20] [--arena simple] [--buffer 10000] [--learning-starts 200] [--repeats 1]
                        [--plain] [--json]

Environment steps per second and updates per second of two learners on the same task, one after the other in
this process (one torch thread each, as a training run has):

- **ours**: `tello_npe.learn.train.train`, the loop `tello-npe train` runs, with the `npe_paper` recipe (NPE-DRL,
  alpha 0.1 +0.05 / 500 updates: the TD passes over s' run from the first update; fuzzy imitation targets,
  brightness and noise augmentation and the mirror, as the recipe trains; `--plain` turns the augmentation and
  the mirror off), for `--episodes` episodes;
- **SB3**: `stable_baselines3.DQN` for exactly as many environment steps as ours made.

What they share: the environment (`train.make_env`: the same TelloNPEEnv, arena, 48 px x 4 frames 3 steps apart,
the nominal world, the teacher's action computed every step, the same training layouts in the same order), the
network, batch 32, one update every `train_frequency` (3) environment steps after `learning_starts`, the replay
capacity (`--buffer`; 10,000 transitions by default: SB3 stores each observation twice, 55 kB a transition at
48 px, so the shipped 400,000 would be 22 GB for it), learning rate 1e-4, gamma 0.99, gradient clip 10, a hard
target copy every 500 updates (SB3 counts env steps: 1,500), epsilon-greedy from 0.3 to 0.05 over 5,000 steps (the
shipped schedule; the teacher never acts), seed 0.

How the networks are matched: ours (tello_npe.learn.network.QNetwork) has two dueling heads of 5 levels
(forward, lateral); SB3's DQN has one discrete head. SB3 gets a 25-action joint head (action a = forward level
a // 5, lateral level a % 5) on the same trunk: its features extractor (`QTrunk`) is our conv encoder, goal layer
and two 256-unit layers (the very modules of a QNetwork), and its head is our `DuelingHead` over the 25 joint
actions (V + A - mean A: 26 outputs, 6,656 parameters, against our 2 x 6 outputs, 3,084 parameters). Everything
before the heads, 99.3% of our 423,724 parameters at 48 px, is the same.

What still differs, by design of each library: ours is double DQN (a third pass, the online network over s',
picks the target's action) with an imitation cross-entropy, MSE, channels-last weights and a fused Adam; SB3's is
DQN (the target network's max), Huber loss, NCHW, its default Adam, and a random action for its first
`learning_starts` steps where ours acts epsilon-greedily. Ours writes a row of curves.csv every episode; its
checkpoints and curve plots (every 25 episodes, a plot at most every 5 minutes: a fixed cost that a 20-minute run
spreads thin, but the first plot's matplotlib import alone took 3-5 s of a one-minute measurement) are left out
(`checkpoint_every` beyond the run), and neither learner validates (`eval_every` 0). The times are of the learning
loops alone: building the environments and the networks, and our final checkpoint and plot, are left out.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3 import DQN
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.dqn.policies import DQNPolicy

from tello_npe.learn.episodes import train_layout_seed
from tello_npe.learn.network import DuelingHead, NetworkConfig, QNetwork, count_parameters
from tello_npe.learn.train import Settings, make_env, resolve_settings, train

RECIPE = "npe_paper"


# -- SB3's side: the same environment with joint actions, the same network -------------------------------


class JointActions(gym.Wrapper):
    """TelloNPEEnv with one Discrete(levels^2) action, a = forward * levels + lateral; episode e resets to training
    layout `train_layout_seed(seed, e)`, the layout ours flies in its episode e."""

    def __init__(self, env, seed: int):
        super().__init__(env)
        self.levels = int(env.action_space.nvec[0])
        self.action_space = spaces.Discrete(self.levels * self.levels)
        self.seed, self.episode = seed, 0

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=train_layout_seed(self.seed, self.episode), options=options)
        self.episode += 1
        return obs, info

    def step(self, action):
        a = int(action)
        return self.env.step(np.array([a // self.levels, a % self.levels], dtype=np.int64))


class QTrunk(BaseFeaturesExtractor):
    """Our Q-network up to its heads: the conv encoder, the goal layer and the shared layers, the very modules of a
    `QNetwork` of that config. SB3 hands the image as floats in 0..255 (normalize_images=False); it is scaled here,
    as our network scales inside."""

    def __init__(self, observation_space, network: dict):
        cfg = NetworkConfig.from_dict(network)
        net = QNetwork(cfg)
        super().__init__(observation_space, features_dim=cfg.hidden[-1])
        self.encoder, self.goal, self.trunk = net.encoder, net.goal, net.trunk

    def forward(self, observations) -> torch.Tensor:
        x = observations["image"] * (1.0 / 255.0)
        return self.trunk(torch.cat([self.encoder(x), self.goal(observations["goal"])], dim=1))


class JointDuelingPolicy(DQNPolicy):
    """SB3's DQN policy with our dueling head over the joint actions in place of its MLP head."""

    def make_q_net(self):
        q = super().make_q_net()
        q.q_net = DuelingHead(q.features_dim, int(self.action_space.n)).to(self.device)
        return q


def sb3_model(s: Settings, env, steps: int) -> DQN:
    """SB3 DQN with our settings for a run of `steps` environment steps (its exploration schedule is a fraction of
    the run: eps_steps / steps gives ours); the module docstring says what is matched and what is not."""
    return DQN(JointDuelingPolicy, env, learning_rate=s.learning_rate, buffer_size=s.buffer_size,
               learning_starts=s.learning_starts, batch_size=s.batch_size, gamma=s.gamma,
               train_freq=(s.train_frequency, "step"), gradient_steps=s.gradient_steps,
               target_update_interval=s.target_update_interval * s.train_frequency,
               exploration_initial_eps=s.eps_start, exploration_final_eps=s.eps_end,
               exploration_fraction=s.eps_steps / steps,
               max_grad_norm=s.max_grad_norm, seed=s.seed, device="cpu", verbose=0,
               policy_kwargs={"features_extractor_class": QTrunk,
                              "features_extractor_kwargs": {"network": s.network_config().to_dict()},
                              "net_arch": [], "normalize_images": False})


# -- the measurement ---------------------------------------------------------------------------------------


def bench_settings(episodes: int, arena: str = "simple", buffer: int = 10_000, learning_starts: int = 200,
                   plain: bool = False, seed: int = 0) -> Settings:
    """The npe_paper recipe on one arena, nominal world, no teacher acting, no validation."""
    given = dict(arena=arena, episodes=episodes, seed=seed, max_minutes=0.0, randomization="nominal", surprise=0,
                 buffer_size=buffer, learning_starts=learning_starts, teacher_act_start=0.0, teacher_act_end=0.0,
                 eps_start=0.3, eps_end=0.05, eps_steps=5_000, eval_every=0, checkpoint_every=1_000_000,
                 log_every=1e9, threads=1)
    if plain:
        given.update(augment=False, mirror_augment=0.0)
    return resolve_settings(RECIPE, given)[0]


def run_ours(s: Settings) -> dict:
    """Our training loop for `s.episodes` episodes: its steps, updates and loop seconds (run.json's)."""
    with tempfile.TemporaryDirectory(prefix="tello-npe-bench-dqn-") as out:
        load = os.getloadavg()[0]
        with contextlib.redirect_stderr(io.StringIO()):  # "barely trained, export will refuse it": no export here
            record = train(s, Path(out), "tello-npe bench dqn", quiet=True)
    p = record["progress"]
    return {"learner": f"ours: npe ({RECIPE} recipe{', --plain' if not s.augment else ''})",
            "env_steps": p["env_steps"], "updates": p["grad_steps"], "seconds": p["wall_seconds"],
            "episodes": p["episodes"], "load": load}


def run_sb3(s: Settings, steps: int) -> dict:
    """SB3 DQN for `steps` environment steps on the same environment: its steps, updates and learn() seconds."""
    import stable_baselines3

    torch.set_num_threads(1)
    env = JointActions(make_env(s.arenas()[0], s), s.seed)
    model = sb3_model(s, env, steps)
    load = os.getloadavg()[0]
    t = time.perf_counter()
    model.learn(total_timesteps=steps)
    seconds = time.perf_counter() - t
    episodes = env.episode
    env.close()
    return {"learner": f"SB3 {stable_baselines3.__version__} DQN, the same network (a 25-action joint dueling head)",
            "env_steps": int(model.num_timesteps), "updates": int(model._n_updates), "seconds": seconds,
            "episodes": episodes, "load": load, "parameters": count_parameters(model.q_net)}


def measure(episodes: int = 20, arena: str = "simple", buffer: int = 10_000, learning_starts: int = 200,
            repeats: int = 1, plain: bool = False) -> dict:
    """`repeats` pairs of runs, ours and SB3 for the same steps; every run's figures, each learner's medians and
    the median of the pairs' ratios.

    The pairs alternate which learner goes first (ours first in pairs 1, 3, ...), so that a machine that speeds
    up or slows down during the measurement (this one's speed drifts by 10-30% over minutes) does not favour
    one side. SB3 runs for as many steps as our first run made (our runs are seeded: the same episodes make
    the same steps, give or take a few)."""
    s = bench_settings(episodes, arena, buffer, learning_starts, plain)
    runs, pairs = [], []
    steps = None
    for i in range(repeats):
        if i % 2 == 0:  # the first pair among them: it sets the steps
            ours = run_ours(s)
            steps = steps or ours["env_steps"]
            theirs = run_sb3(s, steps)
            runs += [ours, theirs]
        else:
            theirs = run_sb3(s, steps)
            ours = run_ours(s)
            runs += [theirs, ours]
        pairs.append((ours, theirs))
    for r in runs:
        r["steps_per_second"] = r["env_steps"] / r["seconds"]
        r["updates_per_second"] = r["updates"] / r["seconds"]
    pair_ratios = [o["steps_per_second"] / t["steps_per_second"] for o, t in pairs]

    def median(who: str, key: str) -> float:
        return statistics.median(r[key] for r in runs if r["learner"].startswith(who))

    cfg = s.network_config()
    return {
        "arena": arena, "image_size": cfg.image_size, "frame_stack": cfg.frame_stack, "frame_spacing": s.frame_spacing,
        "batch_size": s.batch_size, "train_frequency": s.train_frequency, "buffer_size": s.buffer_size,
        "learning_starts": s.learning_starts, "episodes": episodes, "repeats": repeats,
        "parameters_ours": count_parameters(QNetwork(cfg)), "runs": runs,
        "ours": {k: median("ours", k) for k in ("steps_per_second", "updates_per_second")},
        "sb3": {k: median("SB3", k) for k in ("steps_per_second", "updates_per_second")},
        "pair_ratios": pair_ratios, "ratio_median": statistics.median(pair_ratios),
    }


def format_report(m: dict) -> str:
    lines = [f"training throughput, {m['arena']}, {m['image_size']} px x {m['frame_stack']} frames "
             f"({m['frame_spacing']} steps apart), batch {m['batch_size']}, one update every {m['train_frequency']} "
             f"steps after {m['learning_starts']}, replay {m['buffer_size']:,}, 1 torch thread; "
             f"{m['parameters_ours']:,} parameters (ours)",
             f"{'learner':78s} {'episodes':>8s} {'env steps':>9s} {'updates':>8s} {'seconds':>8s} {'steps/s':>8s} "
             f"{'updates/s':>9s} {'load':>5s}"]
    for r in m["runs"]:
        lines.append(f"{r['learner']:78s} {r['episodes']:8d} {r['env_steps']:9,d} {r['updates']:8,d} "
                     f"{r['seconds']:8.1f} {r['steps_per_second']:8.1f} {r['updates_per_second']:9.1f} "
                     f"{r['load']:5.2f}")
    o, t = m["ours"], m["sb3"]
    ratio = lambda k: o[k] / t[k] if t[k] > 0 else float("nan")  # noqa: E731
    lines.append(f"ours / SB3 (medians over {m['repeats']} repeat{'s' if m['repeats'] > 1 else ''}): steps/s "
                 f"{ratio('steps_per_second'):.2f}x, updates/s {ratio('updates_per_second'):.2f}x "
                 "(target: at least 1x; load: the 1-minute load average when each run started)")
    each = " / ".join(f"{r:.2f}" for r in m["pair_ratios"])
    lines.append(f"steps/s ratio of each pair: {each}; their median {m['ratio_median']:.2f}x")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tello-npe bench dqn", description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=20, help="episodes of our loop (SB3 makes as many steps)")
    parser.add_argument("--arena", default="simple", help="arena name or .toml")
    parser.add_argument("--buffer", type=int, default=10_000, help="replay capacity of both, transitions")
    parser.add_argument("--learning-starts", type=int, default=200, help="environment steps before the first update")
    parser.add_argument("--repeats", type=int, default=1,
                        help="pairs of runs, ours and SB3, alternating which goes first (medians reported)")
    parser.add_argument("--plain", action="store_true", help="ours without augmentation and mirror (as SB3)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.repeats < 1 or args.buffer < 100 or args.learning_starts < 0:
        parser.error("--episodes and --repeats at least 1, --buffer at least 100, --learning-starts at least 0")
    m = measure(args.episodes, args.arena, args.buffer, args.learning_starts, args.repeats, args.plain)
    print(json.dumps(m, indent=1) if args.json else format_report(m))
    return 0
