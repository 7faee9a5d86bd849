"""`tello-npe train`: a D3QN policy taught by the non-expert APF teacher in the twin.

One algorithm, three methods (REFERENCE.md §1):

- The agent acts from its own dueling double-DQN (epsilon-greedy); the APF
  teacher's discretised action (and its continuous velocity) is recorded
  beside it in every transition, (s, a_agent, a_teacher, r, s', terminated).
  Whether the teacher acts is a setting (`teacher_act_start` ..
  `teacher_act_end`); the paper's teacher never acts.
- loss = alpha * TD + (1 - alpha) * imitation, where TD is the MSE to the
  double-DQN target summed over both heads, and imitation the cross-entropy
  of each head's Q-values / a temperature (as logits) against the teacher's
  level (or its fuzzy memberships), summed over heads.
- `method`: `imitation` holds alpha at 0 (imitation of the teacher alone, on
  the states the student's own flying reaches once the teacher stops acting,
  DAgger-style: no TD term; what trains the shipped policy); `npe` is NPE-DRL,
  alpha following `AlphaSchedule` (paper: 0.1, +0.05 every 500 gradient
  steps, cap 0.9); `d3qn` fixes alpha at 1: no teacher.
- Frames are stored once in `FrameReplay`; brightness and noise
  augmentation (and the left-right mirror) happen when a batch is sampled.

A fourth method, `ppo`, is no D3QN: the search-and-rescue seed's baseline (REFERENCE.md §2),
Stable-Baselines3 PPO on its laser (or our camera) observation and one of its three rewards, no teacher
(tello_npe/learn/ppo.py; sim/ppo_env.py has the observations and the reward formulas).

Two methods learn from demonstrations collected up front, the teacher flying every step
(tello_npe/learn/demonstrations.py says exactly what each does; `train_with_demonstrations` is their loop):
`bc`, behaviour cloning (alpha 0 on that fixed set alone, no environment step after collection, no DAgger),
and `d3qn-lfd`, DQfD-style (alpha 1 with a large-margin loss on the demonstrations, which stay in the replay's
own never-overwritten partition: pre-training on them, then epsilon-greedy self-play without the teacher).
`--method apf` is refused: the teacher needs no training (`tello-npe eval --method apf` measures it).

A recipe is a TOML file of `Settings` fields (tello_npe/configs/train/NAME.toml,
`--config NAME` or a path); flags given on the command line override it, and
without `--config` the shipped policy's recipe (`shipped`, the `Settings`
defaults) trains. A run directory holds run.json (the recipe's name and path,
the resolved settings, command, progress), curves.csv and curves.png
(learning curves), train.log when started with nohup, checkpoint.pt +
state.json (resume), best.pt (best validation success) and policy.pt (final
weights, what `tello-npe export` reads by default). Checkpoints are plain
tensors loaded with weights_only=True.

Episodes reset with seed `seed * 100_000 + episode`, validation uses seeds
from 5,000,000 and `tello-npe eval` from 10,000,000, so the layouts of the
three never overlap.
"""

from __future__ import annotations

import argparse
import ast
import copy
import csv
import dataclasses
import inspect
import json
import math
import os
import random
import shlex
import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from tello_npe.apf import ESCAPE_SIDES
from tello_npe.arena import is_held_out
from tello_npe.fuzzy import memberships
from tello_npe.learn.demonstrations import (collect_demonstrations, demonstration_capacity, l2_penalty,
                                            large_margin_loss)
from tello_npe.learn.episodes import VALIDATION_SEED_BASE, reset_training_episode, run_episodes
from tello_npe.learn.mirror import mirror_batch
from tello_npe.learn.network import NetworkConfig, QNetwork
from tello_npe.learn.memory import DemoReplay, FrameReplay, augment_torch
from tello_npe.learn.schedule import AlphaSchedule, linear
from tello_npe.policy.runtime import card_path_for, load_card, resolve_model
from tello_npe.route import GOAL_INPUTS, TEACHERS
from tello_npe.tomlfile import read_toml, table_values


@dataclass
class Settings:
    """Everything a training run depends on; a run is reproduced by these and the seed.

    The defaults are the recipe of the policy that ships (tello_npe/configs/train/shipped.toml spells it out).
    """

    method: str = "imitation"
    """imitation: alpha held at 0, imitation of the APF teacher alone (DAgger-style: the teacher acts first, then
    labels the states the student flies into; no TD term); npe: NPE-DRL, alpha_start .. alpha_cap mixes in the TD
    term; d3qn: alpha fixed at 1, no teacher; ppo: Stable-Baselines3 PPO on the search-and-rescue seed's
    observation and rewards (observation, ppo_reward, ppo_*), no teacher (tello_npe/learn/ppo.py); bc: behaviour
    cloning, the teacher's demonstrations collected first (bc_demo_steps), then imitation (alpha 0) of that fixed
    set alone; d3qn-lfd: DQfD-style learning from demonstrations (lfd_*, demo_fraction): TD plus a large-margin
    loss on demonstrations kept in the replay for good, pre-training on them, then self-play without the teacher
    (tello_npe/learn/demonstrations.py); apf is refused: the teacher needs no training (tello-npe eval --method
    apf)"""
    arena: str = "simple,complex,complex,lab,rooms,rooms,corridor,columns"
    """arena name or TOML path; several separated by commas are trained in turn, episode by episode (rooms,
    corridor, columns: generated room families, a new layout every episode)"""
    episodes: int = 100_000
    """training episodes (an upper bound when max_minutes ends the run first)"""
    seed: int = 0
    """seeds torch, numpy, Python and the layouts of the training episodes"""
    max_minutes: float = 45.0
    """minutes of wall clock after which the run stops (and saves); 0 = no limit"""

    image_size: int = 48
    """side of the square camera frames fed to the network, pixels (the paper: 224)"""
    frame_stack: int = 4
    """frames stacked per observation (the paper: 4)"""
    frame_spacing: int = 3
    """environment steps between stacked frames (the paper: 1, the latest frames): 3 with 4 frames sees
    t, t-0.9 s, t-1.8 s, t-2.7 s, and remembers what passed out of the camera's view beside the drone"""
    conv_channels: str = "32,64"
    """conv encoder output channels per layer"""
    conv_kernels: str = "8,5"
    """conv encoder kernel sizes, pixels (the paper: 8,4, which with strides 4,3 never reads the right 4 columns
    of a 48 px image: NetworkConfig.unseen_edge_pixels)"""
    conv_strides: str = "4,2"
    """conv encoder strides, pixels (the paper: 4,3)"""
    goal_hidden: int = 64
    """units of the goal-vector layer"""
    hidden: str = "256,256"
    """units of the layers after the concatenation (method ppo: of the policy's and of the value's layers each)"""

    max_steps: int = 200
    """episode time limit in steps (the paper: 200 in training)"""
    step_seconds: float = 0.3
    """simulated seconds per step"""
    max_speed: float = 1.0
    """m/s of the outer action level"""

    learning_rate: float = 1e-4
    """Adam learning rate (the paper: 1e-4)"""
    batch_size: int = 32
    """minibatch size, transitions (the paper: 64)"""
    gamma: float = 0.99
    """discount per step (read by the TD term: methods npe and d3qn)"""
    buffer_size: int = 400_000
    """replay capacity in frames (= transitions); 400,000 keeps every transition of a 55-minute run: with alpha
    at 0 no teacher label goes stale (the paper's code: 10,000)"""
    learning_starts: int = 1_000
    """environment steps before the first update"""
    train_frequency: int = 3
    """environment steps per update round (the paper: 1)"""
    gradient_steps: int = 1
    """gradient steps per update round"""
    target_update_interval: int = 500
    """gradient steps between hard copies of the online network into the target (the paper: 4, which diverges here)"""
    max_grad_norm: float = 10.0
    """gradient-norm clip; 0 = none"""
    td_loss: str = "mse"
    """mse (the paper) or huber"""

    alpha_start: float = 0.0
    """method npe: alpha at gradient step 0 (loss = alpha TD + (1 - alpha) imitation; imitation holds alpha at
    0, d3qn at 1)"""
    alpha_increment: float = 0.0
    """method npe: alpha added every alpha_interval gradient steps"""
    alpha_interval: int = 3000
    """method npe: gradient steps between alpha increments (the paper: 500)"""
    alpha_cap: float = 0.0
    """method npe: largest alpha (the paper: 0.9)"""
    imitation_targets: str = "fuzzy"
    """level: the imitation cross-entropy's target is the teacher's discretised level (the paper); fuzzy: the
    fuzzy memberships of its continuous velocity in every level (tello_npe.fuzzy.memberships), a soft target
    that already moves while the hard level still says full speed"""
    imitation_temperature: float = 0.2
    """the imitation cross-entropy takes Q / this as logits (the paper: 1). Below 1, a smaller Q margin for the
    teacher's level satisfies it, so TD (which wants the levels' Q close together) and imitation stop pulling
    the same numbers apart"""

    eps_start: float = 0.3
    """epsilon of the epsilon-greedy agent at step 0"""
    eps_end: float = 0.05
    """final epsilon"""
    eps_steps: int = 5_000
    """environment steps over which epsilon falls linearly"""
    teacher: str = "routed"
    """the teacher: apf (the paper's non-expert artificial potential field, pulled straight at the goal: stalls
    where a box stands on the line to the goal, at a wall with a door, in a cup) or routed (the same field pulled
    at a carrot 1.5 m down the shortest collision-free path, tello_npe.route). Both read the true layout"""
    goal_input: str = "goal"
    """what the policy's goal vector points at (tello_npe.route.GOAL_INPUTS, recorded in the card): goal, the goal
    itself; route, the goal down the route planned through the layout's walls (obstacles of kind "wall"), as
    `fly` plans it through the arena file's walls: where a wall stands between the drone and the goal, the bearing
    to a carrot 1.5 m down the route and the route's length"""
    teacher_escape: str = "drone"
    """which way the teacher slides round the nearest obstacle: goal (the side the goal lies, seen from the
    drone; stalls in front of a flat face) or drone (the side of the obstacle the drone is on; tangent sign
    in tello_npe.apf.escape_sign)"""
    teacher_act_start: float = 1.0
    """probability that the teacher's action is executed instead of the agent's, at step 0 (the paper: 0)"""
    teacher_act_end: float = 0.0
    """that probability after teacher_act_steps"""
    teacher_act_steps: int = 30_000
    """environment steps over which the teacher's probability falls linearly"""

    augment: bool = True
    """brightness x U(0.7, 1.3) per frame and Gaussian noise on sampled batches"""
    brightness_low: float = 0.7
    """lower brightness factor"""
    brightness_high: float = 1.3
    """upper brightness factor"""
    noise_std: float = 5.0
    """Gaussian noise std in 0..255 units"""
    randomization: str = "training"
    """the world each training episode is drawn in (sim/randomize.py): nominal (the twin's one camera and the
    arena's colours jittered per layout) or training (camera field of view and pitch, exposure, white balance, blur, noise, JPEG,
    colours, light, video latency, the drone's rc scale and lag, altitude: the ranges go in the card)"""
    camera: str = ""
    """camera.toml the twin renders with (tello-npe camera calibrate); empty: the twin's default camera. With
    randomization training, the world's ranges replace its field of view and pitch, unless camera_margin_deg"""
    camera_margin_deg: float = 0.0
    """with camera: draw each episode's field of view and pitch within this many degrees of the camera file's,
    and fly the nominal episodes with that camera, instead of the world's ranges (a fine-tune for one drone's
    measured camera); 0: the world's ranges"""
    surprise: int = 2
    """at most this many boxes the arena file does not have, mostly on the way to the goal, added to each episode
    (0 to this many, drawn; sim/surprise.py): obstacles the policy must see, not remember"""
    init_from: str = "models/npe_routed.onnx"
    """an exported policy (ONNX) whose network the online and target networks start from (member `seed` modulo
    the members of an ensemble); empty: random weights. The shipped policy fine-tunes models/npe_routed.onnx
    (the previous release's, which imitated the same routed teacher in the same world, never fenced)"""
    fenced: float = 0.35
    """the share of training episodes (drawn per episode from its seed) whose every command goes through the
    flight's geofence as `fly` applies it (sim/envs.py `supervised` with `map_obstacles=False`): the speed caps
    and the per-axis fence clamp over the held-command horizon (`[supervisor] link_outage` + 1 s, the flight's
    defaults), which in a lab-sized room slows nearly every command; no obstacle keep-out, so every box stays
    the policy's to see. The student meets the slowed states the flight puts it in, and the teacher labels them;
    the other episodes keep it off the walls without the fence: a fenced episode never visits the states next
    to a wall, so the more are fenced the fewer wall states the teacher labels (docs/lab-notes/fenced-round.md)"""
    mirror_augment: float = 0.5
    """probability that a sampled transition is replaced by its left-right mirror image (image flipped, goal
    bearing, lateral levels and the teacher's lateral velocity negated: tello_npe.learn.mirror); 0: never"""

    observation: str = "camera"
    """method ppo: what the policy sees: camera (the image stack and the goal vector, as every method) or laser
    (a simulated 2-D range scan, odometry and the distance and bearing to the goal: sim/ppo_env.py)"""
    ppo_reward: str = "simple"
    """method ppo: the seed's reward (formulas in sim/ppo_env.py): simple (+1 at the goal, -1 on a collision, else
    0), risk-seeker (+1, -0.1, else 0) or heuristic ((1000 - steps) at the goal, -10000 on a collision, else minus
    the distance in m plus an attraction near the goal minus a repulsion near obstacles)"""
    laser_rays: int = 36
    """method ppo, observation laser: rays of the scan, spread evenly over laser_fov_deg"""
    laser_fov_deg: float = 360.0
    """method ppo, observation laser: field of view of the scan, degrees centred on the heading (0 < fov <= 360)"""
    laser_range: float = 10.0
    """method ppo, observation laser: m a ray reads at most (also what a ray that hits nothing reads)"""
    laser_noise_std: float = 0.0
    """method ppo, observation laser: m, std of Gaussian noise on the rays that return"""
    ppo_rollout_steps: int = 2048
    """method ppo: environment steps per rollout, each followed by an update round (SB3's n_steps)"""
    ppo_epochs: int = 10
    """method ppo: passes over each rollout per update round, in minibatches of batch_size (SB3's n_epochs)"""
    ppo_clip_range: float = 0.2
    """method ppo: the clipped objective's epsilon, a fraction of the probability ratio"""
    ppo_gae_lambda: float = 0.95
    """method ppo: lambda of the generalised advantage estimate (per step)"""
    ppo_ent_coef: float = 0.0
    """method ppo: weight of the entropy bonus in the loss (SB3's ent_coef; the seed logs the entropy loss)"""

    bc_demo_steps: int = 30_000
    """method bc: environment steps of teacher demonstrations collected before learning (the teacher flies every
    step, on the run's arenas, world and training layouts; the last episode is cut at the count)"""
    bc_updates: int = 1_000_000
    """method bc: gradient steps on the demonstrations after collection (an upper bound when max_minutes ends the
    run first)"""
    demo_eval_updates: int = 10_000
    """methods bc and d3qn-lfd: gradient steps between greedy validation runs (best.pt keeps the best) while
    learning from the demonstrations alone (bc's learning, d3qn-lfd's pre-training), which have no episodes for
    eval_every to count; 0 = none"""
    lfd_demo_steps: int = 30_000
    """method d3qn-lfd: environment steps of teacher demonstrations collected before pre-training (as bc's: the
    same seed and count collect the same ones), kept for the whole run in the replay's own partition, never
    overwritten"""
    lfd_pretrain_updates: int = 10_000
    """method d3qn-lfd: gradient steps on the demonstrations alone before the agent flies (DQfD's pre-training)"""
    demo_fraction: float = 0.25
    """method d3qn-lfd: fraction of each self-play minibatch drawn from the demonstrations (round(fraction x
    batch_size), uniformly; the rest uniformly from the agent's own transitions; all of it while the agent's
    part holds fewer than batch_size)"""
    lfd_margin: float = 0.8
    """method d3qn-lfd: margin l(a_E, a) of the large-margin loss, in Q units, for every level a other than the
    demonstrated a_E, per head (DQfD: 0.8)"""
    lfd_margin_weight: float = 1.0
    """method d3qn-lfd: weight of the large-margin loss J_E (summed over both heads, mean over the batch's
    demonstrations) against the TD term, whose weight is 1 (DQfD's lambda_2: 1)"""
    lfd_l2: float = 1e-5
    """method d3qn-lfd: weight of the L2 term, the sum of the squares of the online network's parameters, in the
    loss (DQfD's lambda_3: 1e-5); 0 = none"""

    threads: int = 1
    """torch intra-op threads; 1 is as fast as 2 on the shared 2-core machine and never stalls under load"""
    bf16: bool = False
    """run the training passes of the networks in bfloat16 (torch.autocast on the CPU); the weights, Adam and the
    losses stay float32, and acting, validation and the export are float32. Off: on an AVX2 CPU without AVX-512
    or AMX (this AMD EPYC) an update takes 62 ms with it against 10.1 ms without (tello-npe bench update, 6x
    slower); on an AMX machine it was 13% faster and made students no better. The nominal recipe sets it, to
    reproduce its model"""
    checkpoint_every: int = 25
    """episodes between checkpoints"""
    eval_every: int = 300
    """episodes between greedy validation runs (best.pt keeps the best); 0 = none"""
    eval_episodes: int = 10
    """validation episodes per arena (method ppo: also the final evaluation's, on tello-npe eval's layouts)"""
    success_window: int = 50
    """episodes in the recent success rate"""
    log_every: float = 60.0
    """seconds between progress lines"""

    def network_config(self) -> NetworkConfig:
        ints = lambda s: tuple(int(v) for v in str(s).split(",") if v.strip())  # noqa: E731
        return NetworkConfig(image_size=self.image_size, frame_stack=self.frame_stack,
                             conv_channels=ints(self.conv_channels), conv_kernels=ints(self.conv_kernels),
                             conv_strides=ints(self.conv_strides), goal_hidden=self.goal_hidden,
                             hidden=ints(self.hidden))

    def npe_schedule(self) -> AlphaSchedule:
        """The alpha schedule of method npe, from the alpha_* fields."""
        return AlphaSchedule(self.alpha_start, self.alpha_increment, self.alpha_interval, self.alpha_cap)

    def alpha_schedule(self) -> AlphaSchedule:
        if self.method in ("d3qn", "d3qn-lfd"):
            return AlphaSchedule.constant(1.0)
        if self.method in ("imitation", "bc"):
            return AlphaSchedule.constant(0.0)
        return self.npe_schedule()

    def demo_steps(self) -> int:
        """Environment steps of teacher demonstrations the method collects first (0: it collects none)."""
        return {"bc": self.bc_demo_steps, "d3qn-lfd": self.lfd_demo_steps}.get(self.method, 0)

    def arenas(self) -> list[str]:
        return [a.strip() for a in self.arena.split(",") if a.strip()]


def highest_alpha(schedule: AlphaSchedule) -> float:
    """The largest alpha a schedule ever reaches."""
    if schedule.increment > 0:
        return schedule.cap
    if schedule.increment < 0:
        return max(schedule.cap, schedule.start)
    return min(schedule.cap, schedule.start)


ALPHA_KEYS = ("alpha_start", "alpha_increment", "alpha_interval", "alpha_cap")
"""Method npe's alpha schedule; the other methods hold alpha fixed and leave these at their defaults."""

CHOICES = {"method": ["imitation", "npe", "d3qn", "ppo", "bc", "d3qn-lfd"],
           "randomization": ["nominal", "training", "stress", "training-narrow"], "td_loss": ["mse", "huber"],
           "teacher": list(TEACHERS), "goal_input": list(GOAL_INPUTS), "teacher_escape": list(ESCAPE_SIDES), "imitation_targets": ["level", "fuzzy"],
           "observation": ["camera", "laser"], "ppo_reward": ["simple", "risk-seeker", "heuristic"]}
"""The values a text setting may take."""

REFUSED_METHODS = {"apf": "the teacher needs no training: tello-npe eval --method apf"}
"""Methods --method accepts only to refuse them, in one line that says what to run instead."""

LIMITS = {
    "episodes": ">=1", "seed": ">=0", "surprise": "0..5", "max_minutes": ">=0", "image_size": ">=8", "frame_stack": ">=1",
    "frame_spacing": ">=1", "goal_hidden": ">=1", "max_steps": ">=1", "step_seconds": ">0", "max_speed": ">0",
    "learning_rate": ">0", "batch_size": ">=1", "gamma": "0..1", "buffer_size": ">=1", "learning_starts": ">=0",
    "train_frequency": ">=1", "gradient_steps": ">=1", "target_update_interval": ">=1", "max_grad_norm": ">=0",
    "alpha_start": "0..1", "alpha_interval": ">=1", "alpha_cap": "0..1", "imitation_temperature": ">0",
    "eps_start": "0..1", "eps_end": "0..1", "eps_steps": ">=0", "teacher_act_start": "0..1",
    "teacher_act_end": "0..1", "teacher_act_steps": ">=0", "brightness_low": ">0", "brightness_high": ">0",
    "noise_std": ">=0", "mirror_augment": "0..1", "fenced": "0..1", "threads": ">=1", "checkpoint_every": ">=1", "eval_every": ">=0",
    "eval_episodes": ">=1", "success_window": ">=1", "log_every": ">=0",
    "laser_rays": ">=1", "laser_fov_deg": ">0", "laser_range": ">0", "laser_noise_std": ">=0",
    "ppo_rollout_steps": ">=2", "ppo_epochs": ">=1", "ppo_clip_range": ">0", "ppo_gae_lambda": "0..1",
    "ppo_ent_coef": ">=0",
    "bc_demo_steps": ">=1", "bc_updates": ">=0", "demo_eval_updates": ">=0", "lfd_demo_steps": ">=1",
    "lfd_pretrain_updates": ">=0", "demo_fraction": "0..1", "lfd_margin": ">=0", "lfd_margin_weight": ">=0",
    "lfd_l2": ">=0",
}
"""The range of each number setting: >0, >=N, or LOW..HIGH (both included)."""

LASER_KEYS = ("laser_rays", "laser_fov_deg", "laser_range", "laser_noise_std")
"""The laser scan of method ppo's laser observation; unread by the camera observation."""

PPO_KEYS = ("observation", "ppo_reward", *LASER_KEYS, "ppo_rollout_steps", "ppo_epochs", "ppo_clip_range",
            "ppo_gae_lambda", "ppo_ent_coef")
"""Method ppo's settings; the other methods leave them at their defaults (what they do: the camera, no PPO)."""

BC_KEYS = ("bc_demo_steps", "bc_updates")
"""Method bc's settings."""

LFD_KEYS = ("lfd_demo_steps", "lfd_pretrain_updates", "demo_fraction", "lfd_margin", "lfd_margin_weight", "lfd_l2")
"""Method d3qn-lfd's settings."""

DEMO_KEYS = ("demo_eval_updates",)
"""Settings of both methods that learn from demonstrations (bc, d3qn-lfd)."""

DEMO_METHODS = ("bc", "d3qn-lfd")
"""The methods that collect the teacher's demonstrations first (tello_npe/learn/demonstrations.py)."""

ADDED_SETTINGS = {"randomization": "nominal", "camera": "", "surprise": 0, "init_from": "", "teacher": "apf",
                  "fenced": 0.0, "camera_margin_deg": 0.0, "goal_input": "goal",
                  **{key: f.default for key, f in Settings.__dataclass_fields__.items()
                     if key in PPO_KEYS + BC_KEYS + LFD_KEYS + DEMO_KEYS}}
"""Settings added after some kept runs were trained, and the value that is what the code did before them."""

DELETED_SETTINGS = {
    "brake_lookahead": 0, "lr_decay_updates": 0, "lr_final": 1e-5, "shift_pixels": 0, "imitation_balance": 0.0,
    "aux_rays": 0, "aux_range": 4.0, "aux_weight": 10.0, "goal_stack": False, "weight_averages": "",
    "snapshot_minutes": 0.0, "teacher_repulsion_gain": 1.0, "teacher_extra_margin": 0.0, "teacher_swirl": 1.0,
    "teacher_view_deg": 0.0, "teacher_memory": False, "teacher_cone_deg": 0.0, "supervised": False,
    "heading": "hold",  # "follow" turned the nose toward the motion: docs/lab-notes/heading-round.md
}
"""Settings measured as no gain or worse and deleted (docs/lab-notes/training-rounds.md), with the value at which
each did nothing: a run record or model card that holds that value trained as today's code does."""

_INERT_UNLESS = {"lr_final": "lr_decay_updates", "aux_range": "aux_rays", "aux_weight": "aux_rays",
                 "teacher_memory": "teacher_view_deg"}
"""Deleted settings that did nothing while another deleted setting kept its do-nothing value."""

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs" / "train"
"""The named recipes: NAME.toml, `--config NAME`."""

DEFAULT_CONFIG = "shipped"
"""The recipe `tello-npe train` trains without --config: the shipped policy's."""

D3QN_DEFAULTS = dict(teacher_act_start=0.0, teacher_act_end=0.0, eps_start=1.0, eps_steps=20_000)
"""`--method d3qn` over a recipe of another method is D3QN without the teacher: it never acts, and exploration
starts from epsilon 1 (flags given still override these)."""

LFD_DEFAULTS = dict(teacher_act_start=0.0, teacher_act_end=0.0)
"""`--method d3qn-lfd` over a recipe of another method: the teacher flies the demonstrations only, never in
self-play (flags given still override these, and check_settings refuses a teacher that acts)."""


PPO_DEFAULTS = dict(learning_rate=3e-4, batch_size=64, max_grad_norm=0.5, hidden="64,64", init_from="",
                    teacher_act_start=0.0, teacher_act_end=0.0)
"""`--method ppo` over a recipe of another method is Stable-Baselines3's PPO as it comes (its learning rate,
minibatch, gradient clip and 64,64 layers), from random weights, and the teacher never acts (flags given still
override these)."""


class ConfigError(ValueError):
    """A recipe or a flag that cannot train: one line naming the file (or flag) and the key."""


def config_names() -> list[str]:
    """The named recipes in tello_npe/configs/train."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.toml"))


def config_path(name_or_path: str) -> Path:
    """NAME (tello_npe/configs/train/NAME.toml) or a path to a TOML file."""
    text = str(name_or_path)
    path = Path(text)
    if path.suffix == ".toml" or os.sep in text or "/" in text:
        if not path.is_file() and path.name == text and (CONFIG_DIR / text).is_file():
            return CONFIG_DIR / text  # `--config shipped.toml`: the named recipe
        if not path.is_file():
            raise ConfigError(f"{path}: file not found")
        return path
    named = CONFIG_DIR / f"{text}.toml"
    if not named.is_file():
        raise ConfigError(f"--config {text}: no such recipe (named: {', '.join(config_names())}; or a TOML path)")
    return named


def _limit_error(value, limit: str) -> str | None:
    if limit == ">0":
        return None if value > 0 else f"must be > 0, got {value!r}"
    if limit.startswith(">="):
        low = float(limit[2:])
        return None if value >= low else f"must be >= {limit[2:]}, got {value!r}"
    low, high = limit.split("..")
    return None if float(low) <= value <= float(high) else f"must lie in [{low}, {high}], got {value!r}"


def check_values(values: dict, where) -> None:
    """Choices and ranges of the given settings; `where(key)` names the file and key (or the flag)."""
    for key, value in values.items():
        if key == "method" and value in REFUSED_METHODS:
            raise ConfigError(f"{where(key)}: method {value}: {REFUSED_METHODS[value]}")
        if key in CHOICES and value not in CHOICES[key]:
            raise ConfigError(f"{where(key)} must be one of {', '.join(CHOICES[key])}, got {value!r}")
        if key in LIMITS and isinstance(value, (int, float)) and not isinstance(value, bool):
            if not math.isfinite(value):
                raise ConfigError(f"{where(key)} must be a finite number, got {value!r}")
            problem = _limit_error(value, LIMITS[key])
            if problem:
                raise ConfigError(f"{where(key)} {problem}")


def check_settings(s: Settings, where) -> None:
    """What no single value says: the method against its alpha schedule, the encoder, the camera file.

    `where(*keys)` names the first of those keys that a file or flag set (or the first, as a default)."""
    check_values(dataclasses.asdict(s), where)
    top = highest_alpha(s.npe_schedule())
    schedule = (f"alpha_start {s.alpha_start:g}, alpha_increment {s.alpha_increment:g}, alpha_cap "
                f"{s.alpha_cap:g}")
    if s.method == "npe" and top <= 0.0:
        raise ConfigError(f"{where('method', *ALPHA_KEYS)}: method npe, but alpha never rises above 0 ({schedule}): "
                          "that is method imitation")
    if s.method == "imitation" and top > 0.0:
        raise ConfigError(f"{where('method', *ALPHA_KEYS)}: method imitation holds alpha at 0, but the alpha schedule "
                          f"rises to {top:g} ({schedule}): that is method npe")
    if s.method != "npe":
        for key in ALPHA_KEYS:
            if getattr(s, key) != getattr(Settings, key):
                held = 0 if s.method in ("imitation", "bc") else 1
                raise ConfigError(f"{where(key, 'method')}: {key} {getattr(s, key)!r}, but the alpha schedule is "
                                  f"method npe's: {s.method} holds alpha at {held}")
    _check_ppo(s, where)
    _check_demonstrations(s, where)
    if s.brightness_high < s.brightness_low:
        raise ConfigError(f"{where('brightness_high', 'brightness_low')}: brightness_high {s.brightness_high:g} "
                          f"must not be below brightness_low {s.brightness_low:g}")
    for key in ("conv_channels", "conv_kernels", "conv_strides", "hidden"):
        parts = [v.strip() for v in str(getattr(s, key)).split(",") if v.strip()]
        if not parts or not all(p.isdigit() and int(p) > 0 for p in parts):
            raise ConfigError(f"{where(key)} must be comma-separated whole numbers > 0, got {getattr(s, key)!r}")
    encoder = where("image_size", "conv_kernels", "conv_strides", "conv_channels")
    try:
        cfg = s.network_config()
    except ValueError as e:
        raise ConfigError(f"{encoder}: {e}") from None
    size = cfg.image_size
    for k, stride in zip(cfg.conv_kernels, cfg.conv_strides):
        if size < k:
            raise ConfigError(f"{encoder}: a {cfg.image_size} px image is too small for conv kernels "
                              f"{s.conv_kernels} with strides {s.conv_strides}")
        size = (size - k) // stride + 1
    if not s.arenas():
        raise ConfigError(f"{where('arena')} names no arena")
    held_out = [a for a in s.arenas() if is_held_out(a)]
    if held_out:
        raise ConfigError(f"{where('arena')}: {held_out[0]} is a held-out family (tello_npe/arenas/heldout/): no "
                          "training run uses one, so that it keeps measuring rooms no policy trained in")
    if s.camera and not Path(s.camera).is_file():
        raise ConfigError(f"{where('camera')}: {s.camera}: file not found")
    if s.camera_margin_deg < 0 or (s.camera_margin_deg > 0 and not s.camera):
        raise ConfigError(f"{where('camera_margin_deg', 'camera')}: camera_margin_deg {s.camera_margin_deg:g} "
                          "must be 0, or above 0 with a camera file to draw around")
    if s.init_from and not resolve_model(s.init_from).is_file():
        raise ConfigError(f"{where('init_from')}: {s.init_from}: file not found")


def _check_ppo(s: Settings, where) -> None:
    """Method ppo's settings against the method and the observation."""
    if s.method != "ppo":
        for key in PPO_KEYS:
            if getattr(s, key) != getattr(Settings, key):
                raise ConfigError(f"{where(key, 'method')}: {key} {getattr(s, key)!r} is method ppo's, but the method "
                                  f"is {s.method}")
        return
    if s.observation != "laser":
        for key in LASER_KEYS:
            if getattr(s, key) != getattr(Settings, key):
                raise ConfigError(f"{where(key, 'observation')}: {key} {getattr(s, key)!r} is the laser's, but the "
                                  f"observation is {s.observation}")
    if s.laser_fov_deg > 360.0:
        raise ConfigError(f"{where('laser_fov_deg')}: laser_fov_deg must lie in (0, 360], got {s.laser_fov_deg!r}")
    if s.init_from:
        raise ConfigError(f"{where('init_from', 'method')}: init_from {s.init_from!r} is an exported Q-network, "
                          "which cannot start a PPO policy: method ppo starts from random weights (init_from = \"\")")
    if s.teacher_act_start > 0.0 or s.teacher_act_end > 0.0:
        raise ConfigError(f"{where('teacher_act_start', 'teacher_act_end', 'method')}: method ppo is on-policy and "
                          f"has no teacher, but the teacher would act (teacher_act_start {s.teacher_act_start:g}, "
                          f"teacher_act_end {s.teacher_act_end:g}): set both to 0")
    if s.batch_size > s.ppo_rollout_steps:
        raise ConfigError(f"{where('batch_size', 'ppo_rollout_steps')}: method ppo: a minibatch of {s.batch_size} "
                          f"is more than a rollout of {s.ppo_rollout_steps} steps")
    if s.bf16:
        raise ConfigError(f"{where('bf16', 'method')}: method ppo runs in float32 (bf16 is the D3QN learner's)")


def _check_demonstrations(s: Settings, where) -> None:
    """The settings of methods bc and d3qn-lfd against the method."""
    own = {"bc": BC_KEYS + DEMO_KEYS, "d3qn-lfd": LFD_KEYS + DEMO_KEYS}.get(s.method, ())
    for key in BC_KEYS + LFD_KEYS + DEMO_KEYS:
        if key not in own and getattr(s, key) != getattr(Settings, key):
            owner = "d3qn-lfd's" if key in LFD_KEYS else "bc's" if key in BC_KEYS else "bc's and d3qn-lfd's"
            raise ConfigError(f"{where(key, 'method')}: {key} {getattr(s, key)!r} is method {owner}, but the method "
                              f"is {s.method}")
    if s.method not in DEMO_METHODS:
        return
    key = "bc_demo_steps" if s.method == "bc" else "lfd_demo_steps"
    if s.demo_steps() < s.batch_size:
        raise ConfigError(f"{where(key, 'batch_size')}: method {s.method}: {s.demo_steps()} demonstrated steps are "
                          f"fewer than one minibatch of {s.batch_size}")
    if s.method == "d3qn-lfd" and (s.teacher_act_start > 0.0 or s.teacher_act_end > 0.0):
        raise ConfigError(f"{where('teacher_act_start', 'teacher_act_end', 'method')}: method d3qn-lfd: the teacher "
                          f"flies the demonstrations only (lfd_demo_steps), never in self-play, but it would act "
                          f"(teacher_act_start {s.teacher_act_start:g}, teacher_act_end {s.teacher_act_end:g}): set "
                          "both to 0")


def load_config(name_or_path: str) -> tuple[Path, dict]:
    """The recipe's file and its settings (checked: unknown keys, types, finiteness, choices, ranges)."""
    path = config_path(name_or_path)
    values = table_values(Settings, read_toml(path, ConfigError), str(path), error=ConfigError)
    check_values(values, lambda key: f"{path}: key '{key}'")
    return path, values


def from_record(settings: dict, source: str) -> Settings:
    """A run record's (or card's) settings as today's Settings: deleted settings at their do-nothing value are
    dropped, and method npe with an alpha that never rises above 0 is method imitation (its old name)."""
    d = dict(settings)
    for key, inert in DELETED_SETTINGS.items():
        if key not in d:
            continue
        value = d.pop(key)
        gate = _INERT_UNLESS.get(key)
        if value != inert and not (gate and settings.get(gate, DELETED_SETTINGS[gate]) == DELETED_SETTINGS[gate]):
            raise ConfigError(f"{source}: {key} = {value!r}: that setting was deleted (no gain, "
                              "docs/lab-notes/training-rounds.md); this version cannot train it")
    for key, before in ADDED_SETTINGS.items():  # settings newer than the record: what the code did before them
        d.setdefault(key, before)
    missing = [f.name for f in dataclasses.fields(Settings) if f.name not in d]
    if missing:
        raise ConfigError(f"{source}: no {', '.join(missing)}: written by an older version")
    unknown = sorted(set(d) - {f.name for f in dataclasses.fields(Settings)})
    if unknown:
        raise ConfigError(f"{source}: unknown settings {', '.join(unknown)}")
    s = Settings(**d)
    if s.method == "npe" and highest_alpha(s.npe_schedule()) <= 0.0:
        s = dataclasses.replace(s, method="imitation")
    if s.method != "npe":  # the schedule those methods never read, as today's code leaves it
        s = dataclasses.replace(s, **{k: getattr(Settings, k) for k in ALPHA_KEYS})
    return s


def _field_docs(cls) -> dict[str, str]:
    """The docstring under each dataclass field (CleanRL's habit), read from the source."""
    docs: dict[str, str] = {}
    body = ast.parse(inspect.getsource(cls)).body[0].body
    for node, nxt in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant):
            docs[node.target.id] = str(nxt.value.value)
    return docs


def add_settings_arguments(parser: argparse.ArgumentParser, cls=Settings) -> None:
    docs = _field_docs(cls)
    group = parser.add_argument_group("settings (each overrides the recipe's; the defaults shown are the shipped "
                                      "recipe's)")
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        # argparse %-formats help strings: a literal "%" in a docstring must reach it as "%%".
        help_text = f"{' '.join(docs.get(f.name, '').split())} (default {f.default})".replace("%", "%%")
        if f.type in (bool, "bool"):
            group.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=None,
                               help=help_text)
        else:
            typ = {"int": int, "float": float, "str": str}.get(f.type if isinstance(f.type, str) else f.type.__name__)
            kw = {"choices": CHOICES[f.name] + (list(REFUSED_METHODS) if f.name == "method" else [])} \
                if f.name in CHOICES else {}
            group.add_argument(flag, dest=f.name, type=typ, default=None, help=help_text, **kw)


def resolve_settings(config: str | None = None, given: dict | None = None,
                     base: Settings | None = None) -> tuple[Settings, dict]:
    """The settings of a run and what its record says of the recipe.

    Without `base`: the recipe `config` (default `shipped`) over the Settings defaults, `D3QN_DEFAULTS` where
    `given` turns a recipe of another method into d3qn, then `given` (the flags). With `base` (a resumed run's
    settings): `given` over it. Everything is checked; a ConfigError names the file and key, or the flag.
    """
    given = dict(given or {})
    origin: dict[str, str] = {k: "flag" for k in given}
    if base is not None:
        s, record = dataclasses.replace(base, **given), {"name": None, "path": None}
    else:
        path, values = load_config(config or DEFAULT_CONFIG)
        s = dataclasses.replace(Settings(), **values)
        origin = {**{k: str(path) for k in values}, **origin}
        if given.get("method") == "d3qn" and values.get("method") != "d3qn":
            s = dataclasses.replace(s, **D3QN_DEFAULTS)
        if given.get("method") == "ppo" and values.get("method") != "ppo":
            s = dataclasses.replace(s, **PPO_DEFAULTS)
        if given.get("method") == "d3qn-lfd" and values.get("method") != "d3qn-lfd":
            s = dataclasses.replace(s, **LFD_DEFAULTS)
        s = dataclasses.replace(s, **given)
        builtin = path.resolve().parent == CONFIG_DIR
        record = {"name": path.stem, "path": f"tello_npe/configs/train/{path.name}" if builtin else str(path),
                  "builtin": builtin}

    def where(*keys: str) -> str:
        key = next((k for k in keys if origin.get(k) == "flag"), None)  # a flag overrides: it is the cause
        key = key or next((k for k in keys if k in origin), keys[0])
        source = origin.get(key)
        if source == "flag":
            return "--" + key.replace("_", "-")
        if source:
            return f"{source}: key '{key}'"
        return f"setting '{key}' (default)"

    check_settings(s, where)
    record["overrides"] = {k: v for k, v in given.items()}
    return s, record


def settings_from_args(args: argparse.Namespace, base: Settings | None = None) -> Settings:
    """The run's settings from parsed arguments (the recipe of --config, or `base`, with the flags given over it)."""
    return resolve_settings(getattr(args, "config", None), _given(args), base)[0]


def _given(args: argparse.Namespace) -> dict:
    return {f.name: getattr(args, f.name) for f in dataclasses.fields(Settings)
            if getattr(args, f.name, None) is not None}


# -- the environment ----------------------------------------------------------------------------


def make_env(arena: str, s: Settings, max_steps: int | None = None, render_frames: bool = True):
    from sim.envs import TelloNPEEnv  # PyBullet and the twin load only for training and evaluation

    from sim.randomize import PRESETS as WORLDS
    from tello_npe.camera import load_camera

    if s.randomization not in WORLDS:
        raise ValueError(f"randomization: {s.randomization!r} is none of {', '.join(WORLDS)}")
    camera = load_camera(s.camera) if s.camera else None
    world = WORLDS[s.randomization]
    if camera is not None and s.camera_margin_deg > 0:
        world = world.around_camera(camera.diagonal_fov_deg, camera.pitch_deg, s.camera_margin_deg)
    return TelloNPEEnv(arena=arena, image_size=s.image_size, frame_stack=s.frame_stack,
                       camera=camera, randomization=world,
                       max_steps=max_steps or s.max_steps, step_seconds=s.step_seconds, max_speed=s.max_speed,
                       frame_spacing=s.frame_spacing, teacher=s.teacher, teacher_escape=s.teacher_escape,
                       surprise=s.surprise, supervised=s.fenced > 0, map_obstacles=False,
                       supervised_share=s.fenced, render_frames=render_frames, goal_input=s.goal_input)


def env_description(env, s: Settings) -> dict:
    """What the model card needs from the environment: actions, speed, goal-feature scaling."""
    from tello_npe import actions, observation

    scale = None
    for name in ("distance_scale", "goal_distance_scale"):
        scale = getattr(env.unwrapped, name, None)
        if scale is not None:
            break
    if scale is None:
        scale = observation.DEFAULT_DISTANCE_SCALE
    goal = {
        "function": "tello_npe.observation.goal_features(distance, bearing, distance_scale)",
        "features": ["distance / distance_scale", "bearing / pi"],
        "distance_scale": float(scale),
        "bearing_scale": 1.0 / math.pi,
        "bearing": "rad from the body x axis, counter-clockwise positive, wrapped to [-pi, pi]",
        "input": s.goal_input,  # tello_npe.route.GOAL_INPUTS: make_env gave every environment this one
    }
    u = env.unwrapped
    world = {"randomization": s.randomization, "ranges": u.randomization.to_dict(),
             "camera": dataclasses.asdict(u.camera), "canonical_camera": dataclasses.asdict(u.canonical)}
    return {
        "world": world,
        "action_levels": list(actions.LEVELS),
        "max_speed": s.max_speed,
        "step_seconds": s.step_seconds,
        "frame_spacing": s.frame_spacing,
        "frame_interval": round(s.frame_spacing * s.step_seconds, 6),
        "max_steps": s.max_steps,
        "goal_features": goal,
    }


def _channels_last(images: torch.Tensor) -> torch.Tensor:
    """A (N, C, S, S) batch laid out as the networks' weights are (see `Learner.__init__`)."""
    return images.contiguous(memory_format=torch.channels_last)


def newest_frame(image: np.ndarray) -> np.ndarray:
    """The newest RGB frame (3, S, S) of a stack (stack*3, S, S), oldest first."""
    return np.ascontiguousarray(image[-3:])


# -- the learner --------------------------------------------------------------------------------


class Learner:
    """Online and target networks, optimiser and the loss (alpha TD + (1 - alpha) imitation)."""

    def __init__(self, s: Settings):
        self.s = s
        # Channels-last weights and inputs halve the conv backward on this CPU (oneDNN), and the fused Adam
        # is one kernel instead of a Python loop over the parameters: together about 40% off an update
        # (docs/lab-notes/training-rounds.md, "Seventh round"). Neither changes what is computed; saved weights
        # load anywhere.
        self.online = QNetwork(s.network_config()).to(memory_format=torch.channels_last)
        self.target = copy.deepcopy(self.online)
        self.target.requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=s.learning_rate, fused=True)
        self.alpha = s.alpha_schedule()
        self.grad_steps = 0
        if s.imitation_targets not in CHOICES["imitation_targets"]:
            raise ValueError(f"imitation_targets: {s.imitation_targets!r} is none of {CHOICES['imitation_targets']}")

    @torch.no_grad()
    def greedy(self, image: np.ndarray, goal: np.ndarray) -> np.ndarray:
        qs = self.online(_channels_last(torch.from_numpy(image[None])),
                         torch.from_numpy(np.asarray(goal, np.float32)[None]))
        return np.array([int(q[0].argmax()) for q in qs], dtype=np.int64)

    def update(self, batch, rng: np.random.Generator | None = None) -> dict:
        """One gradient step on a sampled batch; augmentation draws from torch's (seeded) generator, the mirror
        (`mirror_augment`) from `rng`."""
        s = self.s
        alpha = self.alpha(self.grad_steps)
        need_td = alpha > 0.0
        if s.mirror_augment > 0.0:
            if rng is None:
                raise ValueError("mirror_augment: Learner.update needs the training's rng to draw the mirrored samples")
            batch = mirror_batch(batch, rng.random(len(batch.reward)) < s.mirror_augment)
        x, x2 = torch.from_numpy(batch.obs_image), torch.from_numpy(batch.next_image)
        if s.augment:
            lohi = (s.brightness_low, s.brightness_high)
            x = augment_torch(x, s.frame_stack, lohi, s.noise_std)
            if need_td:
                x2 = augment_torch(x2, s.frame_stack, lohi, s.noise_std)
        x = _channels_last(x)
        if need_td:
            x2 = _channels_last(x2)
        g, g2 = torch.from_numpy(batch.obs_goal), torch.from_numpy(batch.next_goal)
        a = torch.from_numpy(batch.action)
        targets = torch.from_numpy(batch.teacher)  # (B, heads) level indices, or (B, heads, levels) memberships
        if s.imitation_targets == "fuzzy" and alpha < 1.0:
            if batch.teacher_velocity is None or np.isnan(batch.teacher_velocity).any():
                raise ValueError("imitation_targets fuzzy: the batch lacks the teacher's velocity (replay add_step)")
            targets = torch.from_numpy(memberships(batch.teacher_velocity))
        r = torch.from_numpy(batch.reward)
        not_done = 1.0 - torch.from_numpy(batch.terminated)

        # s' through the online network (which only picks the argmax: double DQN) and the target, no graph;
        # then s with a graph (a single batched pass over s and s' is slower on this CPU). While alpha is 0
        # the loss is imitation alone and the passes over s' are skipped (the training loop ran at about 120
        # steps/s instead of 60 while alpha was 0).
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=s.bf16):
            if need_td:
                with torch.no_grad():
                    q_online_next = [q.float() for q in self.online(x2, g2)]
                    q_target_next = [q.float() for q in self.target(x2, g2)]
            q_all = self.online(x, g)
        q_all = [q.float() for q in q_all]  # the losses in float32 (a no-op without bf16)
        td = torch.zeros(())
        imitation = torch.zeros(())
        for h, q in enumerate(q_all):
            if need_td:
                best = q_online_next[h].argmax(dim=1, keepdim=True)
                y = r + s.gamma * not_done * q_target_next[h].gather(1, best).squeeze(1)
                q_taken = q.gather(1, a[:, h:h + 1]).squeeze(1)
                if s.td_loss == "huber":
                    td = td + F.smooth_l1_loss(q_taken, y)
                else:
                    td = td + F.mse_loss(q_taken, y)
            if alpha < 1.0:
                imitation = imitation + F.cross_entropy(q / s.imitation_temperature, targets[:, h])
        loss = alpha * td + (1.0 - alpha) * imitation if alpha < 1.0 else td
        margin = None
        if s.method == "d3qn-lfd":  # DQfD: + the large-margin loss on the demonstrations, per head, + L2
            margin = torch.zeros(())
            if batch.demo is not None and batch.demo.any():
                shown = torch.from_numpy(np.asarray(batch.demo, dtype=bool))
                for h, q in enumerate(q_all):
                    margin = margin + large_margin_loss(q[shown], a[shown, h], s.lfd_margin)
            loss = loss + s.lfd_margin_weight * margin
            if s.lfd_l2 > 0:
                loss = loss + s.lfd_l2 * l2_penalty(self.online)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if s.max_grad_norm > 0:
            torch.nn.utils.clip_grad_norm_(self.online.parameters(), s.max_grad_norm, foreach=True)
        self.optimizer.step()
        self.grad_steps += 1
        if self.grad_steps % s.target_update_interval == 0:
            self.target.load_state_dict(self.online.state_dict())
        out = {"loss": loss.item(), "td": td.item() if need_td else math.nan, "imitation": imitation.item(),
               "alpha": alpha}
        if margin is not None:
            out["margin"] = margin.item()
        return out


# -- curves -------------------------------------------------------------------------------------

PLOT_EVERY_SECONDS = 300.0
"""curves.png is redrawn at most this often while training (and at the end): a plot takes about 0.8 s, which
every 25 episodes was 4% of a run's time"""

CURVE_FIELDS = ["episode", "arena", "outcome", "return", "steps", "env_steps", "grad_steps", "wall_seconds",
                "alpha", "epsilon", "loss", "td", "imitation", "success_recent", "validation_success"]

DEMO_CURVE_FIELDS = CURVE_FIELDS + ["phase", "margin"]
"""curves.csv of methods bc and d3qn-lfd: phase is demo (an episode the teacher flew), learn (bc) or pretrain
(d3qn-lfd: a round of updates on the demonstrations, no episode: outcome empty) or self-play (d3qn-lfd: an
episode the agent flew); margin is d3qn-lfd's large-margin term."""

DEMO_ROUND_UPDATES = 1000
"""Methods bc and d3qn-lfd: gradient steps on the demonstrations alone per curves.csv row and checkpoint."""


def plot_curves(csv_path: Path, png_path: Path, window: int = 50) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(open(csv_path)))
    if not rows:
        return
    if "phase" in rows[0]:
        return _plot_demo_curves(rows, csv_path, png_path, window)
    ep = np.array([int(r["episode"]) for r in rows])
    succ = np.array([r["outcome"] == "success" for r in rows], dtype=float)
    coll = np.array([r["outcome"] in ("collision", "out_of_bounds") for r in rows], dtype=float)
    ret = np.array([float(r["return"]) for r in rows])
    loss = np.array([float(r["loss"]) if r["loss"] not in ("", "nan") else np.nan for r in rows])
    alpha = np.array([float(r["alpha"]) for r in rows])
    roll = lambda v: np.array([v[max(0, i - window + 1): i + 1].mean() for i in range(len(v))])  # noqa: E731
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    ax = axes[0, 0]
    ax.plot(ep, roll(succ), label=f"success ({window}-episode mean)")
    ax.plot(ep, roll(coll), label="collision / out of bounds")
    val = [(int(r["episode"]), float(r["validation_success"])) for r in rows if r["validation_success"] not in ("",)]
    if val:
        ax.plot(*zip(*val), "o-", label="greedy validation success")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("episode")
    ax.legend(fontsize=8)
    axes[0, 1].plot(ep, roll(ret))
    axes[0, 1].set_title("return (rolling mean)")
    axes[1, 0].plot(ep, loss)
    axes[1, 0].set_yscale("log")
    axes[1, 0].set_title("loss (episode mean)")
    axes[1, 1].plot(ep, alpha)
    axes[1, 1].set_title("alpha")
    for a in axes.flat:
        a.set_xlabel("episode")
    fig.suptitle(csv_path.parent.name)
    fig.tight_layout()
    fig.savefig(png_path, dpi=90)
    plt.close(fig)


def _plot_demo_curves(rows: list[dict], csv_path: Path, png_path: Path, window: int) -> None:
    """curves.png of methods bc and d3qn-lfd: episodes (the teacher's, then the agent's) and updates apart."""
    import matplotlib.pyplot as plt

    number = lambda v: float(v) if v not in ("", "nan") else np.nan  # noqa: E731
    episodes = [r for r in rows if r["outcome"]]
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    roll = lambda v: np.array([v[max(0, i - window + 1): i + 1].mean() for i in range(len(v))])  # noqa: E731
    for phase, who in (("demo", "the teacher"), ("self-play", "the agent")):  # each rolled on its own
        part = [r for r in episodes if r["phase"] == phase]
        if not part:
            continue
        ep = np.array([int(r["episode"]) for r in part])
        succ = np.array([r["outcome"] == "success" for r in part], dtype=float)
        coll = np.array([r["outcome"] in ("collision", "out_of_bounds") for r in part], dtype=float)
        axes[0, 0].plot(ep, roll(succ), label=f"{who}: success ({window}-episode mean)")
        axes[0, 0].plot(ep, roll(coll), label=f"{who}: collision / out of bounds")
        axes[0, 1].plot(ep, roll(np.array([number(r["return"]) for r in part])), label=who)
    axes[0, 0].set_ylim(-0.02, 1.02)
    axes[0, 0].set_xlabel("episode")
    axes[0, 0].legend(fontsize=8)
    axes[0, 1].set_title("return (rolling mean)")
    axes[0, 1].set_xlabel("episode")
    updates = np.array([int(r["grad_steps"]) for r in rows])
    for key in ("loss", "td", "imitation", "margin"):
        values = np.array([number(r[key]) for r in rows])
        if np.isfinite(values).any() and np.nanmax(np.abs(values)) > 0:
            axes[1, 0].plot(updates, values, label=key)
    axes[1, 0].set_yscale("log")
    axes[1, 0].set_title("loss (per episode or round of updates)")
    axes[1, 0].legend(fontsize=8)
    val = [(int(r["grad_steps"]), float(r["validation_success"])) for r in rows if r["validation_success"] != ""]
    if val:
        axes[1, 1].plot(*zip(*val), "o-")
    axes[1, 1].set_ylim(-0.02, 1.02)
    axes[1, 1].set_title("greedy validation success")
    for a in axes[1]:
        a.set_xlabel("update")
    fig.suptitle(csv_path.parent.name)
    fig.tight_layout()
    fig.savefig(png_path, dpi=90)
    plt.close(fig)


# -- the loop -----------------------------------------------------------------------------------


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _save_checkpoint(out: Path, learner: Learner, state: dict, rng: np.random.Generator) -> None:
    tmp = out / "checkpoint.pt.tmp"
    torch.save({"online": learner.online.state_dict(), "target": learner.target.state_dict(),
                "optimizer": learner.optimizer.state_dict(), "torch_rng": torch.get_rng_state()}, tmp)
    os.replace(tmp, out / "checkpoint.pt")
    state = dict(state, grad_steps=learner.grad_steps, numpy_rng=rng.bit_generator.state)
    (out / "state.json.tmp").write_text(json.dumps(state))
    os.replace(out / "state.json.tmp", out / "state.json")


def _set_threads(s: Settings) -> None:
    torch.set_num_threads(max(1, s.threads))
    import cv2

    cv2.setNumThreads(max(1, s.threads))  # its own pool on every core otherwise: two runs side by side then fight
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # only settable once per process, before any parallel work
        pass


def _start_from(learner: Learner, s: Settings, quiet: bool) -> None:
    """init_from: the exported policy's network into the online and target networks."""
    from tello_npe.learn.warm_start import load_onnx_member

    path = resolve_model(s.init_from)
    deeper = _deeper_stack_than(path, s)
    member = load_onnx_member(path, learner.online, s.seed, widen_frames=bool(deeper))
    learner.target.load_state_dict(learner.online.state_dict())
    if not quiet:
        widened = f", its {deeper} frames the newest of {s.frame_stack}" if deeper else ""
        print(f"starting from {s.init_from} (member {member}{widened})", flush=True)


def _deeper_stack_than(path: Path, s: Settings) -> int:
    """The exported network's frame stack where this run stacks more frames at the same interval, else 0.

    Only then can its first convolution be widened (warm_start.widen_first_conv): the old frames' times
    must be the newest frames' times of the deeper stack. The card next to the graph says them.
    """
    card_path = card_path_for(path)
    if not card_path.is_file():
        return 0
    card = load_card(card_path)
    stack, interval = card.get("frame_stack"), card.get("frame_interval")
    if not isinstance(stack, int) or stack >= s.frame_stack:
        return 0
    if interval is None or abs(float(interval) - s.frame_spacing * s.step_seconds) > 1e-6:
        raise ConfigError(f"init_from {s.init_from}: its {stack} frames are {interval} s apart "
                          f"({card_path}: frame_interval), this run's {s.frame_stack} frames "
                          f"{s.frame_spacing * s.step_seconds:g} s: a deeper stack can only start from the same interval")
    return stack


def _note_unseen_edge(cfg: NetworkConfig, quiet: bool) -> None:
    if cfg.unseen_edge_pixels and not quiet:
        print(f"note: the convolutions never read the right {cfg.unseen_edge_pixels} columns and bottom "
              f"{cfg.unseen_edge_pixels} rows of the {cfg.image_size} px image (kernels {cfg.conv_kernels}, strides "
              f"{cfg.conv_strides}); --conv-kernels 8,5 --conv-strides 4,2 reads all of a 48 px image", flush=True)


def _start_run(s: Settings, out: Path, quiet: bool, warm_start: bool = True):
    """What every Q-learning method does first: the run folder, threads and seeds, one environment per arena,
    the learner (warm-started from `init_from` unless resuming). (rng, arenas, envs, learner)."""
    out.mkdir(parents=True, exist_ok=True)
    _set_threads(s)
    seed_everything(s.seed)
    rng = np.random.default_rng(s.seed)
    arenas = s.arenas()
    envs = {a: make_env(a, s) for a in arenas}
    learner = Learner(s)
    if s.init_from and warm_start:
        _start_from(learner, s, quiet)
    _note_unseen_edge(learner.online.config, quiet)
    return rng, arenas, envs, learner


def train(s: Settings, out: Path, command: str, resume: bool = False, quiet: bool = False,
          config: dict | None = None) -> dict:
    """Train; returns the final progress record (also in out/run.json). `config` is what the record says of the
    recipe (`resolve_settings`). Method ppo is tello_npe.learn.ppo's (no resume)."""
    if s.method == "ppo":
        if resume:
            raise ValueError("method ppo: a PPO run does not resume; start a new run")
        from tello_npe.learn.ppo import train_ppo

        return train_ppo(s, out, command, quiet=quiet, config=config)
    if s.method in DEMO_METHODS:
        if resume:
            raise ValueError(f"method {s.method}: a run that learns from demonstrations does not resume (they live in "
                             "memory only); start a new run")
        return train_with_demonstrations(s, out, command, quiet=quiet, config=config)
    rng, arenas, envs, learner = _start_run(s, out, quiet, warm_start=not resume)
    cfg = learner.online.config
    replay = FrameReplay(s.buffer_size, (3, cfg.image_size, cfg.image_size), cfg.frame_stack,
                         goal_dim=cfg.goal_dim, spacing=s.frame_spacing)

    state = {"episodes": 0, "env_steps": 0, "wall_seconds": 0.0, "best_validation": -1.0}
    curves_path = out / "curves.csv"
    if resume:
        if not (out / "checkpoint.pt").exists():
            raise FileNotFoundError(f"{out}/checkpoint.pt: nothing to resume")
        ck = torch.load(out / "checkpoint.pt", map_location="cpu", weights_only=True)
        learner.online.load_state_dict(ck["online"])
        learner.target.load_state_dict(ck["target"])
        learner.optimizer.load_state_dict(ck["optimizer"])
        for group in learner.optimizer.param_groups:  # a resumed optimiser keeps its old rate otherwise
            group["lr"] = s.learning_rate
        torch.set_rng_state(ck["torch_rng"])
        saved = json.loads((out / "state.json").read_text())
        rng.bit_generator.state = saved.pop("numpy_rng")
        learner.grad_steps = saved.pop("grad_steps")
        state.update(saved)
        if curves_path.exists():  # drop curve rows written after the checkpoint
            rows = [r for r in csv.DictReader(open(curves_path)) if int(r["episode"]) <= state["episodes"]]
            with open(curves_path, "w", newline="") as f:
                w = csv.DictWriter(f, CURVE_FIELDS)
                w.writeheader()
                w.writerows(rows)
    else:
        with open(curves_path, "w", newline="") as f:
            csv.DictWriter(f, CURVE_FIELDS).writeheader()

    record = {
        "method": s.method,
        "arena": s.arena,
        "seed": s.seed,
        "command": command,
        "config": config,
        "settings": dataclasses.asdict(s),
        "network": cfg.to_dict(),
        "env": env_description(next(iter(envs.values())), s),
        "torch": torch.__version__,
    }

    def write_record(status: str) -> None:
        record["status"] = status
        record["progress"] = {k: state[k] for k in ("episodes", "env_steps", "wall_seconds", "best_validation")}
        record["progress"]["grad_steps"] = learner.grad_steps
        (out / "run.json").write_text(json.dumps(record, indent=2) + "\n")

    write_record("training")
    recent = deque(maxlen=s.success_window)
    if resume and curves_path.exists():
        for r in list(csv.DictReader(open(curves_path)))[-s.success_window:]:
            recent.append(r["outcome"] == "success")
    steps_since_start = 0
    t_start = time.monotonic() - state["wall_seconds"]
    t_log, steps_at_log = time.monotonic(), state["env_steps"]
    t_plot = -math.inf
    rate = 0.0
    last = {"loss": math.nan, "td": math.nan, "imitation": math.nan, "alpha": learner.alpha(learner.grad_steps)}
    curve_file = open(curves_path, "a", newline="")
    curve_writer = csv.DictWriter(curve_file, CURVE_FIELDS)
    stop_reason = "done"
    try:
        while state["episodes"] < s.episodes:
            if s.max_minutes > 0 and time.monotonic() - t_start > 60 * s.max_minutes:
                stop_reason = "time limit"
                break
            ep = state["episodes"]
            arena, env, obs, info = reset_training_episode(envs, arenas, s.seed, ep)
            replay.start_episode(newest_frame(obs["image"]), obs["goal"])
            teacher = np.asarray(info["teacher_action"], dtype=np.int64)
            teacher_velocity = info.get("teacher_velocity")
            ep_return, ep_steps, losses = 0.0, 0, []
            while True:
                t = state["env_steps"]
                eps = linear(s.eps_start, s.eps_end, s.eps_steps, t)
                p_teacher = linear(s.teacher_act_start, s.teacher_act_end, s.teacher_act_steps, t)
                u = rng.random()
                if u < p_teacher:
                    action = teacher.copy()
                elif u < p_teacher + (1 - p_teacher) * eps:
                    action = rng.integers(0, cfg.n_levels, size=cfg.n_heads)
                else:
                    action = learner.greedy(obs["image"], obs["goal"])
                obs, reward, terminated, truncated, info = env.step(action)
                replay.add_step(action, teacher, reward, newest_frame(obs["image"]), obs["goal"], terminated,
                                teacher_velocity)
                teacher = np.asarray(info["teacher_action"], dtype=np.int64)
                teacher_velocity = info.get("teacher_velocity")
                ep_return += float(reward)
                ep_steps += 1
                state["env_steps"] += 1
                steps_since_start += 1
                if steps_since_start >= s.learning_starts and state["env_steps"] % s.train_frequency == 0:
                    for _ in range(s.gradient_steps):
                        need_next = learner.alpha(learner.grad_steps) > 0.0  # imitation alone reads no s'
                        batch = replay.sample(s.batch_size, rng, need_next)
                        last = learner.update(batch, rng)
                        losses.append((last["loss"], last["td"], last["imitation"]))
                now = time.monotonic()
                if now - t_log >= s.log_every:
                    rate = (state["env_steps"] - steps_at_log) / (now - t_log)
                    t_log, steps_at_log = now, state["env_steps"]
                    if not quiet:
                        sr = np.mean(recent) if recent else float("nan")
                        print(f"ep {ep}/{s.episodes} | success({len(recent)}) {sr:.2f} | alpha {last['alpha']:.2f} "
                              f"| loss {last['loss']:.4f} | eps {eps:.2f} | {rate:.0f} steps/s | "
                              f"{state['env_steps']} steps | {(now - t_start) / 60:.1f} min", flush=True)
                if terminated or truncated:
                    break
            outcome = info.get("outcome") or ("timeout" if truncated else "unknown")
            recent.append(outcome == "success")
            state["episodes"] += 1
            state["wall_seconds"] = time.monotonic() - t_start
            mean = np.mean(losses, axis=0) if losses else [math.nan] * 3
            row = {"episode": state["episodes"], "arena": Path(arena).stem, "outcome": outcome,
                   "return": round(ep_return, 4), "steps": ep_steps, "env_steps": state["env_steps"],
                   "grad_steps": learner.grad_steps, "wall_seconds": round(state["wall_seconds"], 2),
                   "alpha": round(learner.alpha(learner.grad_steps), 4), "epsilon": round(eps, 4),
                   "loss": f"{mean[0]:.6g}", "td": f"{mean[1]:.6g}", "imitation": f"{mean[2]:.6g}",
                   "success_recent": round(float(np.mean(recent)), 4), "validation_success": ""}
            if s.eval_every and state["episodes"] % s.eval_every == 0:
                val = validate(learner, envs, s, state["episodes"])
                row["validation_success"] = round(val, 4)
                if not quiet:
                    print(f"validation after {state['episodes']} episodes: success {val:.2f}", flush=True)
                if val >= state["best_validation"]:
                    state["best_validation"] = val
                    torch.save(learner.online.state_dict(), out / "best.pt")
            curve_writer.writerow(row)
            curve_file.flush()
            if state["episodes"] % s.checkpoint_every == 0:
                _save_checkpoint(out, learner, state, rng)
                write_record("training")
                if time.monotonic() - t_plot >= PLOT_EVERY_SECONDS:
                    plot_curves(curves_path, out / "curves.png", s.success_window)
                    t_plot = time.monotonic()
    except KeyboardInterrupt:  # Ctrl-C: keep what was learned, marked as stopped
        stop_reason = "interrupted"
    finally:
        curve_file.close()
    state["wall_seconds"] = time.monotonic() - t_start
    _save_checkpoint(out, learner, state, rng)
    torch.save(learner.online.state_dict(), out / "policy.pt")
    write_record("finished" if stop_reason == "done" else f"stopped ({stop_reason})")
    plot_curves(curves_path, out / "curves.png", s.success_window)
    if learner.grad_steps < 1000:  # export.MIN_UPDATES: say so now, not when eval shows 0%
        print(f"warning: {out} made {learner.grad_steps} updates (learning starts after {s.learning_starts} steps; "
              f"this run took {state['env_steps']}): its network is barely trained and export will refuse it "
              "without --allow-untrained", file=sys.stderr, flush=True)
    if not quiet:
        print(f"finished: {state['episodes']} episodes, {state['env_steps']} steps, {learner.grad_steps} updates "
              f"in {state['wall_seconds'] / 60:.1f} min ({stop_reason}); wrote {out}/policy.pt", flush=True)
    return record


def train_with_demonstrations(s: Settings, out: Path, command: str, quiet: bool = False,
                              config: dict | None = None) -> dict:
    """Methods bc and d3qn-lfd (tello_npe/learn/demonstrations.py says what each does): the teacher's
    demonstrations first, then learning on them alone (bc; d3qn-lfd's pre-training), then (d3qn-lfd) self-play.
    The run directory is every method's (run.json, curves.csv with a phase column, checkpoint.pt, best.pt,
    policy.pt); it does not resume. Returns the final record."""
    rng, arenas, envs, learner = _start_run(s, out, quiet)
    cfg = learner.online.config
    frame_shape = (3, cfg.image_size, cfg.image_size)
    span = (cfg.frame_stack - 1) * s.frame_spacing + 1
    demo_steps = s.demo_steps()
    demos = FrameReplay(demonstration_capacity(demo_steps, span), frame_shape, cfg.frame_stack, goal_dim=cfg.goal_dim,
                        spacing=s.frame_spacing, overwrite=False)
    lfd = s.method == "d3qn-lfd"
    agent = FrameReplay(s.buffer_size, frame_shape, cfg.frame_stack, goal_dim=cfg.goal_dim,
                        spacing=s.frame_spacing) if lfd else None
    sampler = DemoReplay(demos, agent, s.demo_fraction) if lfd else demos

    state = {"episodes": 0, "env_steps": 0, "wall_seconds": 0.0, "best_validation": -1.0}
    record = {
        "method": s.method, "arena": s.arena, "seed": s.seed, "command": command, "config": config,
        "settings": dataclasses.asdict(s), "network": cfg.to_dict(),
        "env": env_description(next(iter(envs.values())), s), "torch": torch.__version__,
        "demonstrations": {"steps": 0, "episodes": 0},
    }

    def write_record(status: str) -> None:
        record["status"] = status
        record["progress"] = {k: state[k] for k in ("episodes", "env_steps", "wall_seconds", "best_validation")}
        record["progress"]["grad_steps"] = learner.grad_steps
        (out / "run.json").write_text(json.dumps(record, indent=2) + "\n")

    curves_path = out / "curves.csv"
    curve_file = open(curves_path, "w", newline="")
    curve_writer = csv.DictWriter(curve_file, DEMO_CURVE_FIELDS)
    curve_writer.writeheader()
    write_record("training")
    recent = deque(maxlen=s.success_window)
    t_start = time.monotonic()
    t_log, t_plot = time.monotonic(), -math.inf
    stop_reason = "done"

    def over_time() -> bool:
        return s.max_minutes > 0 and time.monotonic() - t_start > 60 * s.max_minutes

    def say(text: str) -> None:
        if not quiet:
            print(f"{text} | {(time.monotonic() - t_start) / 60:.1f} min", flush=True)

    def keep(row: dict) -> None:
        state["wall_seconds"] = time.monotonic() - t_start
        full = {k: "" for k in DEMO_CURVE_FIELDS}
        full.update({"episode": state["episodes"], "env_steps": state["env_steps"], "grad_steps": learner.grad_steps,
                     "wall_seconds": round(state["wall_seconds"], 2), "alpha": learner.alpha(learner.grad_steps),
                     **row})
        curve_writer.writerow(full)
        curve_file.flush()

    def validate_now(row: dict, after: str) -> None:
        val = validate(learner, envs, s, state["episodes"])
        row["validation_success"] = round(val, 4)
        say(f"validation after {after}: success {val:.2f}")
        if val >= state["best_validation"]:
            state["best_validation"] = val
            torch.save(learner.online.state_dict(), out / "best.pt")

    def checkpoint() -> None:
        nonlocal t_plot
        _save_checkpoint(out, learner, state, rng)
        write_record("training")
        if time.monotonic() - t_plot >= PLOT_EVERY_SECONDS:
            plot_curves(curves_path, out / "curves.png", s.success_window)
            t_plot = time.monotonic()

    def losses_row(losses: list[dict]) -> dict:
        mean = lambda k: f"{np.mean([d[k] for d in losses]):.6g}" if losses else "nan"  # noqa: E731
        return {"loss": mean("loss"), "td": mean("td"), "imitation": mean("imitation"),
                "margin": mean("margin") if lfd else ""}

    def demonstrated(r: dict) -> None:
        nonlocal t_log
        state["episodes"] += 1
        state["env_steps"] += r["steps"]
        recent.append(r["outcome"] == "success")
        keep({"arena": Path(r["arena"]).stem, "outcome": r["outcome"], "return": round(r["return"], 4),
              "steps": r["steps"], "epsilon": 0.0, "loss": "nan", "td": "nan", "imitation": "nan",
              "margin": "nan" if lfd else "", "success_recent": round(float(np.mean(recent)), 4), "phase": "demo"})
        if time.monotonic() - t_log >= s.log_every:
            t_log = time.monotonic()
            say(f"demonstrations: {state['env_steps']}/{demo_steps} steps, {state['episodes']} episodes, teacher "
                f"success({len(recent)}) {np.mean(recent):.2f}")

    def learn_alone(total: int, phase: str, need_next: bool) -> bool:
        """`total` updates on the demonstrations alone, in rounds; False when the time ran out."""
        nonlocal t_log
        done = 0
        while done < total:
            losses = []
            n = min(DEMO_ROUND_UPDATES, total - done)
            for _ in range(n):
                if over_time():
                    break
                losses.append(learner.update(sampler.sample(s.batch_size, rng, need_next), rng))
            if losses:
                before, done = done, done + len(losses)
                row = {"phase": phase, **losses_row(losses)}
                if s.demo_eval_updates and done // s.demo_eval_updates > before // s.demo_eval_updates:
                    validate_now(row, f"{learner.grad_steps} updates ({phase})")
                keep(row)
                checkpoint()
                if time.monotonic() - t_log >= s.log_every:
                    t_log = time.monotonic()
                    say(f"{phase}: {done}/{total} updates | loss {losses[-1]['loss']:.4f}")
            if len(losses) < n:
                return False
        return True

    try:
        # 1. the teacher flies every step
        summary = collect_demonstrations(envs, arenas, s.seed, demo_steps, demos, should_stop=over_time,
                                         on_episode=demonstrated)
        demos.freeze()
        record["demonstrations"] = summary
        write_record("training")
        say(f"demonstrations: {summary['steps']} steps in {summary['episodes']} episodes, the teacher reached the "
            f"goal in {summary['successes']} of {summary['complete']} complete ones")
        if summary["steps"] < demo_steps:
            stop_reason = "time limit"
        # 2. learning on them alone: bc's whole learning, d3qn-lfd's pre-training
        elif not learn_alone(s.bc_updates if not lfd else s.lfd_pretrain_updates, "pretrain" if lfd else "learn",
                             need_next=lfd):
            stop_reason = "time limit"
        # 3. d3qn-lfd: self-play, the agent alone, epsilon-greedy; TD on all samples, the margin on the demonstrated
        elif lfd:
            recent.clear()
            played, steps, last = 0, 0, {"loss": math.nan}
            while played < s.episodes:
                if over_time():
                    stop_reason = "time limit"
                    break
                ep = state["episodes"]
                arena, env, obs, info = reset_training_episode(envs, arenas, s.seed, ep)
                agent.start_episode(newest_frame(obs["image"]), obs["goal"])
                ep_return, ep_steps, losses = 0.0, 0, []
                while True:
                    eps = linear(s.eps_start, s.eps_end, s.eps_steps, steps)
                    if rng.random() < eps:
                        action = rng.integers(0, cfg.n_levels, size=cfg.n_heads)
                    else:
                        action = learner.greedy(obs["image"], obs["goal"])
                    obs, reward, terminated, truncated, info = env.step(action)
                    # no teacher label: its own action where the teacher's goes, no velocity; no loss reads them
                    agent.add_step(action, action, reward, newest_frame(obs["image"]), obs["goal"], terminated)
                    ep_return += float(reward)
                    ep_steps += 1
                    steps += 1
                    state["env_steps"] += 1
                    if steps % s.train_frequency == 0:
                        for _ in range(s.gradient_steps):
                            last = learner.update(sampler.sample(s.batch_size, rng, True), rng)
                            losses.append(last)
                    if time.monotonic() - t_log >= s.log_every:
                        t_log = time.monotonic()
                        sr = np.mean(recent) if recent else float("nan")
                        say(f"self-play ep {played}/{s.episodes} | success({len(recent)}) {sr:.2f} | loss "
                            f"{last['loss']:.4f} | eps {eps:.2f} | {state['env_steps']} steps")
                    if terminated or truncated:
                        break
                outcome = info.get("outcome") or ("timeout" if truncated else "unknown")
                recent.append(outcome == "success")
                played += 1
                state["episodes"] += 1
                row = {"arena": Path(arena).stem, "outcome": outcome, "return": round(ep_return, 4),
                       "steps": ep_steps, "epsilon": round(eps, 4), "success_recent": round(float(np.mean(recent)), 4),
                       "phase": "self-play", **losses_row(losses)}
                if s.eval_every and played % s.eval_every == 0:
                    validate_now(row, f"{played} self-play episodes")
                keep(row)
                if played % s.checkpoint_every == 0:
                    checkpoint()
    except KeyboardInterrupt:  # Ctrl-C: keep what was learned, marked as stopped
        stop_reason = "interrupted"
    finally:
        curve_file.close()
    record["demonstrations"]["steps"] = demos.transitions_added  # also when cut short by Ctrl-C
    state["wall_seconds"] = time.monotonic() - t_start
    _save_checkpoint(out, learner, state, rng)
    torch.save(learner.online.state_dict(), out / "policy.pt")
    write_record("finished" if stop_reason == "done" else f"stopped ({stop_reason})")
    plot_curves(curves_path, out / "curves.png", s.success_window)
    if learner.grad_steps < 1000:  # export.MIN_UPDATES
        print(f"warning: {out} made {learner.grad_steps} updates: its network is barely trained and export will "
              "refuse it without --allow-untrained", file=sys.stderr, flush=True)
    if not quiet:
        print(f"finished: {state['episodes']} episodes ({record['demonstrations'].get('episodes', 0)} demonstrated), "
              f"{state['env_steps']} steps, {learner.grad_steps} updates in {state['wall_seconds'] / 60:.1f} min "
              f"({stop_reason}); wrote {out}/policy.pt", flush=True)
    return record


def validate(learner: Learner, envs: dict, s: Settings, episodes_done: int) -> float:
    """Greedy success rate on fixed validation layouts (disjoint from training and from `tello-npe eval`)."""
    seeds = [VALIDATION_SEED_BASE + i for i in range(s.eval_episodes)]
    act = lambda image, goal: learner.greedy(image, goal)  # noqa: E731
    results = []
    for env in envs.values():
        results += run_episodes(act, env, seeds)
    return float(np.mean([r["outcome"] == "success" for r in results]))


# -- CLI ----------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="run directory (runs/NAME)")
    parser.add_argument("--config", default=None, metavar="NAME_OR_PATH",
                        help=f"the recipe: a name in tello_npe/configs/train ({', '.join(config_names())}) or a "
                             f"TOML file of settings; flags given override it (default: {DEFAULT_CONFIG}, the "
                             "shipped policy's recipe, whose values are the defaults shown below). docs/training.md "
                             "says what each recipe reproduces")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its checkpoint (its settings; flags given override; "
                             "the replay memory refills)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    add_settings_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from tello_npe.arena import ArenaError, load_arena

    out = Path(args.out)
    base = None
    try:
        if args.resume:
            record_path = out / "run.json"
            if not record_path.exists():
                print(f"error: {record_path} not found: nothing to resume", file=sys.stderr)
                return 2
            if args.config:
                print("error: --config with --resume: a resumed run keeps its own settings (flags override them)",
                      file=sys.stderr)
                return 2
            base = from_record(json.loads(record_path.read_text())["settings"], str(record_path))
            if base.method == "ppo":
                print(f"error: {record_path}: method ppo: a PPO run does not resume; start a new run",
                      file=sys.stderr)
                return 2
            if base.method in DEMO_METHODS:
                print(f"error: {record_path}: method {base.method}: a run that learns from demonstrations does not "
                      "resume (they live in memory only); start a new run", file=sys.stderr)
                return 2
        s, config = resolve_settings(args.config, _given(args), base)
        for name in dict.fromkeys(s.arenas()):  # a bad arena file is refused before the run's folder exists
            load_arena(name)
    except (ConfigError, ArenaError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    command = "tello-npe " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[0].endswith(
        ("tello-npe", "__main__.py", "cli.py")) else " ".join(shlex.quote(a) for a in sys.argv)
    if args.resume:  # the run's own command and recipe
        old = json.loads((out / "run.json").read_text())
        command, config = old["command"], old.get("config")
    train(s, out, command, resume=args.resume, quiet=args.quiet, config=config)
    return 0
