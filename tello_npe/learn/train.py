"""`tello-npe train`: NPE-DRL (D3QN guided by the non-expert APF teacher) in the twin.

One algorithm, top to bottom (REFERENCE.md §1):

- The agent acts from its own dueling double-DQN (epsilon-greedy); the APF
  teacher's discretised action is recorded beside it in every transition,
  (s, a_agent, a_teacher, r, s', terminated). Whether the teacher ever acts
  is a setting (`teacher_act_start` .. `teacher_act_end`); the paper's
  teacher never acts.
- loss = alpha * TD + (1 - alpha) * imitation, where TD is the MSE to the
  double-DQN target summed over both heads, and imitation the cross-entropy
  of each head's Q-values (as logits) against the teacher's level, summed
  over heads. alpha follows `AlphaSchedule` (paper: 0.1, +0.05 every 500
  gradient steps, cap 0.9). `--method d3qn` fixes alpha at 1: no teacher.
- Frames are stored once in `FrameReplay`; brightness and noise
  augmentation happen when a batch is sampled.

A run directory holds run.json (settings, command, progress), curves.csv
and curves.png (learning curves), train.log when started with nohup,
checkpoint.pt + state.json (resume), best.pt (best validation success) and
policy.pt (final weights, what `tello-npe export` reads by default).
Checkpoints are plain tensors loaded with weights_only=True.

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
from tello_npe.fuzzy import memberships
from tello_npe.learn.episodes import VALIDATION_SEED_BASE, run_episodes, train_layout_seed
from tello_npe.learn.network import NetworkConfig, QNetwork
from tello_npe.learn.mirror import LATERAL, mirror_batch
from tello_npe.learn.replay import FrameReplay, augment_torch, shift_torch
from tello_npe.learn.schedule import AlphaSchedule, linear



@dataclass
class Settings:
    """Everything a training run depends on; a run is reproduced by these and the seed."""

    method: str = "npe"
    """npe: alpha schedule with the APF teacher's imitation loss; d3qn: alpha fixed at 1, no teacher"""
    arena: str = "simple"
    """arena name or TOML path; several separated by commas are trained in turn, episode by episode"""
    episodes: int = 600
    """training episodes"""
    seed: int = 0
    """seeds torch, numpy, Python and the layouts of the training episodes"""
    max_minutes: float = 0.0
    """stop (and save) after this many minutes of wall clock; 0 = no limit"""

    image_size: int = 48
    """side of the square camera frames fed to the network, pixels (the paper: 224)"""
    frame_stack: int = 3
    """frames stacked per observation (the paper: 4)"""
    frame_spacing: int = 1
    """environment steps between stacked frames (the paper: 1, the latest frames): 3 with 4 frames sees
    t, t-0.9 s, t-1.8 s, t-2.7 s, and remembers what passed out of the camera's view beside the drone"""
    conv_channels: str = "32,64"
    """conv encoder output channels per layer"""
    conv_kernels: str = "8,4"
    """conv encoder kernel sizes"""
    conv_strides: str = "4,3"
    """conv encoder strides"""
    goal_hidden: int = 64
    """units of the goal-vector layer"""
    hidden: str = "256,256"
    """units of the layers after the concatenation"""

    max_steps: int = 200
    """episode time limit in steps (the paper: 200 in training)"""
    step_seconds: float = 0.3
    """simulated seconds per step"""
    max_speed: float = 1.0
    """m/s of the outer action level"""

    learning_rate: float = 1e-4
    """Adam learning rate (the paper: 1e-4)"""
    lr_decay_updates: int = 0
    """cosine decay of the learning rate from learning_rate to lr_final over this many updates, then lr_final
    (0: constant). A 44-minute imitation run on this CPU makes about 110,000 updates"""
    lr_final: float = 1e-5
    """the learning rate at the end of lr_decay_updates"""
    batch_size: int = 32
    """minibatch size (the paper: 64)"""
    gamma: float = 0.99
    """discount"""
    buffer_size: int = 30_000
    """replay capacity in frames (= transitions); the paper's code 10,000"""
    learning_starts: int = 1_000
    """environment steps before the first update"""
    train_frequency: int = 2
    """environment steps per update round (the paper: 1)"""
    gradient_steps: int = 1
    """gradient steps per update round"""
    target_update_interval: int = 500
    """gradient steps between hard copies of the online network into the target (the paper: 4, which diverges here)"""
    max_grad_norm: float = 10.0
    """gradient-norm clip; 0 = none"""
    td_loss: str = "mse"
    """mse (the paper) or huber"""

    alpha_start: float = 0.1
    """alpha at gradient step 0 (loss = alpha TD + (1 - alpha) imitation)"""
    alpha_increment: float = 0.05
    """alpha added every alpha_interval gradient steps"""
    alpha_interval: int = 2000
    """gradient steps between alpha increments (the paper: 500)"""
    alpha_cap: float = 0.5
    """largest alpha (the paper: 0.9)"""
    imitation_balance: float = 0.0
    """the imitation cross-entropy weighs each teacher level by (its frequency) ** -this, per head (0: the
    paper, unweighted). The teacher says full speed ahead in about 9 of 10 steps; braking and dodging are
    the rare levels that decide a collision"""
    imitation_targets: str = "level"
    """level: the imitation cross-entropy's target is the teacher's discretised level (the paper); fuzzy: the
    fuzzy memberships of its continuous velocity in every level (tello_npe.fuzzy.memberships), a soft target
    that already moves while the hard level still says full speed"""
    brake_lookahead: int = 0
    """imitate, on the forward head, the most cautious of the teacher's levels (and velocities) at s and at the
    next this many states of its episode (0: the teacher's own at s). The teacher brakes 1-2 steps before a
    collision at full speed and the students' collisions are where they flew on through that; asking for the
    brake 2 steps early was measured worse (docs/training.md, seventh round)"""
    imitation_temperature: float = 1.0
    """the imitation cross-entropy takes Q / this as logits (the paper: 1). Below 1, a smaller Q margin for the
    teacher's level satisfies it, so TD (which wants the levels' Q close together) and imitation stop pulling
    the same numbers apart"""

    eps_start: float = 0.3
    """epsilon of the epsilon-greedy agent at step 0"""
    eps_end: float = 0.05
    """final epsilon"""
    eps_steps: int = 5_000
    """environment steps over which epsilon falls linearly"""
    teacher_view_deg: float = 0.0
    """0: the teacher repels from the nearest obstacle all around (the authors'); else only from obstacles
    within ± this many degrees of the heading, i.e. roughly what the camera sees"""
    teacher_memory: bool = False
    """with teacher_view_deg: the teacher repels from the obstacles in view at the times of the stacked frames,
    i.e. from what the observation can know (camera-limited teacher with the student's memory)"""
    teacher_escape: str = "goal"
    """which way the teacher slides round the nearest obstacle: goal (the side the goal lies, seen from the
    drone; stalls in front of a flat face) or drone (the side of the obstacle the drone is on; tangent sign
    in tello_npe.apf.escape_sign)"""
    teacher_repulsion_gain: float = 1.0
    """the teacher's repulsion gain (1: the authors'); larger reacts farther from an obstacle"""
    teacher_extra_margin: float = 0.0
    """m: the teacher repels from the obstacles inflated by the arena's collision clearance plus this"""
    teacher_swirl: float = 1.0
    """the teacher's tangential term as a fraction of its repulsion (0: the authors'); larger slides round an
    obstacle instead of braking in front of it"""
    teacher_act_start: float = 0.5
    """probability that the teacher's action is executed instead of the agent's, at step 0 (the paper: 0)"""
    teacher_act_end: float = 0.0
    """that probability after teacher_act_steps"""
    teacher_act_steps: int = 20_000
    """environment steps over which the teacher's probability falls linearly"""

    aux_rays: int = 0
    """training-only depth target: a head on the image features predicts the distance to the nearest obstacle or
    wall along this many directions from -90 to +90 degrees of the heading (0: none; it is not exported)"""
    aux_range: float = 4.0
    """m: those distances are clipped here and divided by it"""
    aux_weight: float = 10.0
    """weight of the aux head's mean squared error in the loss"""

    augment: bool = True
    """brightness x U(0.7, 1.3) per frame and Gaussian noise on sampled batches"""
    brightness_low: float = 0.7
    """lower brightness factor"""
    brightness_high: float = 1.3
    """upper brightness factor"""
    noise_std: float = 5.0
    """Gaussian noise std in 0..255 units"""
    shift_pixels: int = 0
    """random translation of sampled images by up to this many pixels each way, edges replicated, every frame
    of a sample alike (DrQ); 0: none"""
    goal_stack: bool = False
    """feed the goal vector at the times of every stacked frame, oldest first (2 x frame_stack features), not
    only the newest: with the heading held, how the drone moved since each frame it remembers"""
    randomization: str = "nominal"
    """the world each training episode is drawn in (sim/randomize.py): nominal (the twin's one camera and the
    arena's colours) or training (camera field of view and pitch, exposure, white balance, blur, noise, JPEG,
    colours, light, video latency, the drone's rc scale and lag, altitude: the ranges go in the card)"""
    camera: str = ""
    """camera.toml the twin renders with (tello-npe camera calibrate); empty: the twin's default camera. With
    randomization training, the field of view and pitch are drawn around nothing: the ranges replace them"""
    mirror_augment: float = 0.0
    """probability that a sampled transition is replaced by its left-right mirror image (image flipped, goal
    bearing, lateral levels and the teacher's lateral velocity negated: tello_npe.learn.mirror); 0: never"""

    threads: int = 1
    """torch intra-op threads; 1 is as fast as 2 on the shared 2-core machine and never stalls under load"""
    bf16: bool = False
    """run the training passes of the networks in bfloat16 (torch.autocast on the CPU: this machine's AMX
    units); the weights, Adam and the losses stay float32, and acting, validation and the export are float32.
    13% off an update at 48 px, 26% at 64 px (scripts/bench_update.py); alone it made students no better
    (docs/training.md, eighth round); `imitation-mirror-full` uses it for the speed"""
    weight_averages: str = ""
    """decays of exponential moving averages of the online weights (Polyak averaging), comma-separated, each
    saved as average-DECAY.pt beside policy.pt (0.9998: about the last 5,000 updates); empty: none. They do not
    change training: they are a smoother read of its last minutes"""
    snapshot_minutes: float = 0.0
    """save the online weights as snapshot-MINUTE.pt every this many minutes of wall clock (0: never), e.g. for
    an ensemble of a run's last snapshots (tello-npe export with several weights)"""
    checkpoint_every: int = 25
    """episodes between checkpoints"""
    eval_every: int = 50
    """episodes between greedy validation runs (best.pt keeps the best); 0 = none"""
    eval_episodes: int = 20
    """validation episodes per arena"""
    success_window: int = 50
    """episodes in the recent success rate"""
    log_every: float = 10.0
    """seconds between progress lines"""

    def network_config(self) -> NetworkConfig:
        ints = lambda s: tuple(int(v) for v in str(s).split(",") if v.strip())  # noqa: E731
        return NetworkConfig(image_size=self.image_size, frame_stack=self.frame_stack,
                             conv_channels=ints(self.conv_channels), conv_kernels=ints(self.conv_kernels),
                             conv_strides=ints(self.conv_strides), goal_hidden=self.goal_hidden,
                             hidden=ints(self.hidden), aux_outputs=self.aux_rays,
                             goal_dim=2 * (self.frame_stack if self.goal_stack else 1))

    def alpha_schedule(self) -> AlphaSchedule:
        if self.method == "d3qn":
            return AlphaSchedule.constant(1.0)
        return AlphaSchedule(self.alpha_start, self.alpha_increment, self.alpha_interval, self.alpha_cap)

    def average_decays(self) -> list[float]:
        decays = [float(v) for v in str(self.weight_averages).split(",") if v.strip()]
        for d in decays:
            if not 0.0 < d < 1.0:
                raise ValueError(f"weight_averages: decay {d} must lie strictly between 0 and 1")
        return decays

    def arenas(self) -> list[str]:
        return [a.strip() for a in self.arena.split(",") if a.strip()]


_GUIDED = dict(frame_stack=4, frame_spacing=3, imitation_temperature=0.2, teacher_escape="drone",
               teacher_act_start=1.0, teacher_act_end=0.0, teacher_act_steps=30_000, alpha_start=0.0,
               alpha_increment=0.05, alpha_interval=3_000, alpha_cap=0.3, buffer_size=100_000)

_WIDE_BERTH = dict(teacher_repulsion_gain=3.0, teacher_extra_margin=0.2, teacher_swirl=3.0)
"""A teacher that reacts about 0.5 m earlier and slides round an obstacle more than it brakes in front of it."""

_IMITATION_MIRROR = dict(_GUIDED, alpha_increment=0.0, alpha_cap=0.0, imitation_targets="fuzzy", mirror_augment=0.5)

PRESETS: dict[str, dict] = {
    # What trained models/npe_guided.onnx (the default of `fly` until the fifth round): 4 frames 3 steps apart
    # (2.7 s of memory); the teacher flies first (probability 1 falling to 0 over 30k steps) and is imitated
    # alone (alpha 0) for the first 3,000 updates, then alpha rises by 0.05 every 3,000 updates to 0.3;
    # imitation temperature 0.2; the all-seeing teacher sliding round the flank it is on (teacher_escape
    # "drone"); a 100k-frame replay. docs/training.md: 97% / 54% / 88% (simple / complex / lab), 44 minutes.
    "guided": _GUIDED,
    # `guided` with alpha held at 0: imitation of the teacher alone, no RL (the ablation behind
    # models/npe_imitation.onnx: 97% / 70% / 86%, better in `complex` than with RL at this budget).
    "imitation": dict(_GUIDED, alpha_increment=0.0, alpha_cap=0.0),
    # `imitation` with fuzzy targets: the memberships of the teacher's velocity in every level (docs/training.md,
    # fourth round: level with hard targets for one network; two of them made the fourth round's ensemble).
    "imitation-fuzzy": dict(_GUIDED, alpha_increment=0.0, alpha_cap=0.0, imitation_targets="fuzzy"),
    # `imitation-fuzzy` with every sampled transition mirrored left-right with probability 0.5 (fifth round):
    # two runs side by side, exported as one mirrored ensemble, are models/npe_mirror.onnx, the default of `fly`
    # from the fifth to the ninth round (100% / 84% / 91%, 44 minutes).
    "imitation-mirror": _IMITATION_MIRROR,
    # `imitation-mirror` keeping every transition of a 44-minute run (a 400,000-frame replay: with alpha at 0 no
    # teacher label goes stale, so nothing need be thrown away), an encoder that reads the whole 48 px image
    # (kernels 8, 5 and strides 4, 2; the 8, 4 / 4, 3 of the other presets never reads its right 4 columns:
    # NetworkConfig.unseen_edge_pixels), one update every 3 steps instead of 2 (more layouts per update) and the
    # training passes in bfloat16 (ninth round, docs/training.md). Two runs side by side, exported as one
    # mirrored ensemble, are models/npe.onnx, the default of `fly` (100% / 85% / 96%, 44 minutes).
    "imitation-mirror-full": dict(_IMITATION_MIRROR, buffer_size=400_000, conv_kernels="8,5", conv_strides="4,2",
                                  train_frequency=3, bf16=True),
    # `imitation-mirror-full` in a randomised world (sim/randomize.py TRAINING: camera, picture, colours, light,
    # latency, drone) over the three home arenas and the three training families (rooms, corridor, columns).
    "robust": dict(_IMITATION_MIRROR, buffer_size=400_000, conv_kernels="8,5", conv_strides="4,2",
                   train_frequency=3, randomization="training",
                   arena="simple,complex,complex,lab,rooms,rooms,corridor,columns"),
    # `guided` (alpha rising to 0.3: NPE-DRL's TD term) with fuzzy targets and the mirror (fifth round).
    "guided-mirror": dict(_GUIDED, imitation_targets="fuzzy", mirror_augment=0.5),
    # `guided` and `imitation` with the wide-berth teacher (_WIDE_BERTH).
    "guided-wide": dict(_GUIDED, **_WIDE_BERTH),
    "imitation-wide": dict(_GUIDED, alpha_increment=0.0, alpha_cap=0.0, **_WIDE_BERTH),
    # `imitation` and `guided` with the training-only depth head (9 rays, -90..+90 degrees; docs/training.md).
    "imitation-depth": dict(_GUIDED, alpha_increment=0.0, alpha_cap=0.0, aux_rays=9),
    "guided-depth": dict(_GUIDED, aux_rays=9),
    # The defaults: what trained models/npe_v1.onnx, the first policy (3 frames one step apart).
    "cpu": {},
    # 4 frames 3 steps apart, imitation temperature 0.2, the teacher limited to what those frames could show
    # (the previous session's npe4x3, superseded by `guided` on all three arenas).
    "memory": dict(frame_stack=4, frame_spacing=3, imitation_temperature=0.2, teacher_view_deg=35.0,
                   teacher_memory=True),
    # The authors' code (REFERENCE.md §1): 224x224x4, batch 64, one update per step, target copy every 4
    # updates, alpha 0.1 +0.05 / 500 updates up to 0.9, replay 10,000, the teacher never acts. For a GPU.
    "paper": dict(image_size=224, frame_stack=4, batch_size=64, train_frequency=1, target_update_interval=4,
                  buffer_size=10_000, alpha_interval=500, alpha_cap=0.9, eps_start=1.0, eps_steps=20_000,
                  teacher_act_start=0.0, teacher_act_end=0.0, frame_spacing=1, imitation_temperature=1.0,
                  teacher_view_deg=0.0, teacher_memory=False),
}
"""Named starting points; flags given on the command line override them."""


CHOICES = {"method": ["npe", "d3qn"], "randomization": ["nominal", "training", "stress"], "td_loss": ["mse", "huber"], "teacher_escape": list(ESCAPE_SIDES),
           "imitation_targets": ["level", "fuzzy"]}
"""The values a text setting may take."""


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
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        # argparse %-formats help strings: a literal "%" in a docstring must reach it as "%%".
        help_text = f"{docs.get(f.name, '')} (default {f.default})".replace("%", "%%")
        if f.type in (bool, "bool"):
            parser.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=None,
                                help=help_text)
        else:
            typ = {"int": int, "float": float, "str": str}.get(f.type if isinstance(f.type, str) else f.type.__name__)
            kw = {"choices": CHOICES[f.name]} if f.name in CHOICES else {}
            parser.add_argument(flag, dest=f.name, type=typ, default=None, help=help_text, **kw)


D3QN_DEFAULTS = dict(teacher_act_start=0.0, teacher_act_end=0.0, eps_start=1.0, eps_steps=20_000)
"""`--method d3qn` is D3QN without the teacher: it never acts, and exploration starts from epsilon 1."""


def settings_from_args(args: argparse.Namespace, base: Settings | None = None) -> Settings:
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(Settings)
             if getattr(args, f.name, None) is not None}
    if base is None:
        base = Settings(**PRESETS[getattr(args, "preset", None) or "cpu"])
        if given.get("method", base.method) == "d3qn":
            base = dataclasses.replace(base, **D3QN_DEFAULTS)
    return dataclasses.replace(base, **given)


# -- the environment ----------------------------------------------------------------------------


def make_env(arena: str, s: Settings, max_steps: int | None = None):
    from sim.envs import TelloNPEEnv  # PyBullet and the twin load only for training and evaluation

    from sim.randomize import PRESETS as WORLDS
    from tello_npe.camera import load_camera

    if s.randomization not in WORLDS:
        raise ValueError(f"randomization: {s.randomization!r} is none of {', '.join(WORLDS)}")
    return TelloNPEEnv(arena=arena, image_size=s.image_size, frame_stack=s.frame_stack,
                       camera=load_camera(s.camera) if s.camera else None, randomization=WORLDS[s.randomization],
                       max_steps=max_steps or s.max_steps, step_seconds=s.step_seconds, max_speed=s.max_speed,
                       teacher_view_deg=s.teacher_view_deg or None,
                       teacher_memory=s.teacher_memory and bool(s.teacher_view_deg),  # view 0: the authors' teacher
                       frame_spacing=s.frame_spacing, teacher_escape=s.teacher_escape,
                       teacher_repulsion_gain=s.teacher_repulsion_gain, teacher_extra_margin=s.teacher_extra_margin,
                       teacher_swirl=s.teacher_swirl, aux_rays=s.aux_rays, aux_range=s.aux_range,
                       goal_stack=s.goal_stack)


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
    }
    if s.goal_stack:
        goal["stack"] = s.frame_stack
        goal["stacking"] = ("the features at the times of the stacked frames, oldest first, frame_interval apart "
                            "(tello_npe.observation.StepStack, TimedStack); the first of an episode fills the stack")
    u = env.unwrapped
    world = {"randomization": s.randomization, "ranges": u.randomization.to_dict(),
             "camera": dataclasses.asdict(u.camera)}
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
    """Online and target networks, optimiser and the NPE-DRL loss."""

    def __init__(self, s: Settings):
        self.s = s
        # Channels-last weights and inputs halve the conv backward on this CPU (oneDNN), and the fused Adam
        # is one kernel instead of a Python loop over the parameters: together about 40% off an update
        # (docs/training.md, "Seventh round"). Neither changes what is computed; saved weights load anywhere.
        self.online = QNetwork(s.network_config()).to(memory_format=torch.channels_last)
        self.target = copy.deepcopy(self.online)
        self.target.requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=s.learning_rate, fused=True)
        self.alpha = s.alpha_schedule()
        self.grad_steps = 0
        self.teacher_counts = np.zeros((self.online.config.n_heads, self.online.config.n_levels))
        """teacher levels seen so far, per head (for imitation_balance)"""
        if s.imitation_targets not in CHOICES["imitation_targets"]:
            raise ValueError(f"imitation_targets: {s.imitation_targets!r} is none of {CHOICES['imitation_targets']}")
        self.averages = {d: copy.deepcopy(self.online).requires_grad_(False) for d in s.average_decays()}
        """decay -> a network holding the exponential moving average of the online weights"""

    def learning_rate(self, grad_steps: int) -> float:
        """The learning rate of update number `grad_steps` (lr_decay_updates: a cosine from learning_rate down)."""
        s = self.s
        if s.lr_decay_updates <= 0:
            return s.learning_rate
        done = min(1.0, grad_steps / s.lr_decay_updates)
        return s.lr_final + (s.learning_rate - s.lr_final) * 0.5 * (1.0 + math.cos(math.pi * done))

    def update_averages(self) -> None:
        online = list(self.online.parameters())
        for decay, avg in self.averages.items():
            torch._foreach_lerp_(list(avg.parameters()), online, 1.0 - decay)

    def count_teacher(self, teacher) -> None:
        self.teacher_counts[np.arange(len(teacher)), np.asarray(teacher)] += 1

    def level_weights(self, head: int):
        """Per-level weights of the imitation loss, (frequency) ** -balance, averaging 1 over the data seen."""
        if self.s.imitation_balance <= 0 or self.teacher_counts[head].sum() == 0:
            return None
        counts = self.teacher_counts[head] + 1.0  # a level never seen yet still gets a finite weight
        if head == LATERAL and self.s.mirror_augment > 0:  # the labels trained on: mirrored with that probability
            counts = (1.0 - self.s.mirror_augment) * counts + self.s.mirror_augment * counts[::-1]
        freq = counts / counts.sum()
        w = freq ** -self.s.imitation_balance
        return torch.as_tensor(w / float((freq * w).sum()), dtype=torch.float32)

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
        if s.shift_pixels > 0:
            x = shift_torch(x, s.shift_pixels)
            if need_td:
                x2 = shift_torch(x2, s.shift_pixels)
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
        teacher = torch.from_numpy(batch.teacher)
        targets = teacher  # (B, heads) level indices, or (B, heads, levels) memberships
        if s.imitation_targets == "fuzzy":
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
            q_all, aux_pred = self.online.forward_with_aux(x, g)
        q_all = [q.float() for q in q_all]  # the losses in float32 (a no-op without bf16)
        if aux_pred is not None:
            aux_pred = aux_pred.float()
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
                imitation = imitation + F.cross_entropy(q / s.imitation_temperature, targets[:, h],
                                                        weight=self.level_weights(h))
        loss = alpha * td + (1.0 - alpha) * imitation if alpha < 1.0 else td
        aux_loss = None
        if aux_pred is not None:  # the depth rays: teaches the encoder distance, whatever alpha is
            aux_loss = F.mse_loss(aux_pred, torch.from_numpy(batch.aux))
            loss = loss + s.aux_weight * aux_loss
        for group in self.optimizer.param_groups:  # every update: a resumed optimiser keeps its old rate otherwise
            group["lr"] = self.learning_rate(self.grad_steps)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if s.max_grad_norm > 0:
            torch.nn.utils.clip_grad_norm_(self.online.parameters(), s.max_grad_norm, foreach=True)
        self.optimizer.step()
        self.update_averages()
        self.grad_steps += 1
        if self.grad_steps % s.target_update_interval == 0:
            self.target.load_state_dict(self.online.state_dict())
        out = {"loss": loss.item(), "td": td.item() if need_td else math.nan, "imitation": imitation.item(),
               "alpha": alpha, "lr": self.optimizer.param_groups[0]["lr"]}
        if aux_loss is not None:
            out["aux"] = aux_loss.item()
        return out


# -- curves -------------------------------------------------------------------------------------

PLOT_EVERY_SECONDS = 300.0
"""curves.png is redrawn at most this often while training (and at the end): a plot takes about 0.8 s, which
every 25 episodes was 4% of a run's time"""

CURVE_FIELDS = ["episode", "arena", "outcome", "return", "steps", "env_steps", "grad_steps", "wall_seconds",
                "alpha", "epsilon", "loss", "td", "imitation", "success_recent", "validation_success"]


def plot_curves(csv_path: Path, png_path: Path, window: int = 50) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(open(csv_path)))
    if not rows:
        return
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


# -- the loop -----------------------------------------------------------------------------------


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _save_checkpoint(out: Path, learner: Learner, state: dict, rng: np.random.Generator) -> None:
    tmp = out / "checkpoint.pt.tmp"
    torch.save({"online": learner.online.state_dict(), "target": learner.target.state_dict(),
                "optimizer": learner.optimizer.state_dict(), "torch_rng": torch.get_rng_state(),
                "teacher_counts": torch.from_numpy(learner.teacher_counts),
                "averages": {str(d): avg.state_dict() for d, avg in learner.averages.items()}}, tmp)
    os.replace(tmp, out / "checkpoint.pt")
    state = dict(state, grad_steps=learner.grad_steps, numpy_rng=rng.bit_generator.state)
    (out / "state.json.tmp").write_text(json.dumps(state))
    os.replace(out / "state.json.tmp", out / "state.json")


def train(s: Settings, out: Path, command: str, resume: bool = False, quiet: bool = False) -> dict:
    """Train; returns the final progress record (also in out/run.json)."""
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(max(1, s.threads))
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # only settable once per process, before any parallel work
        pass
    seed_everything(s.seed)
    rng = np.random.default_rng(s.seed)
    arenas = s.arenas()
    envs = {a: make_env(a, s) for a in arenas}
    learner = Learner(s)
    cfg = learner.online.config
    if cfg.unseen_edge_pixels and not quiet:
        print(f"note: the convolutions never read the right {cfg.unseen_edge_pixels} columns and bottom "
              f"{cfg.unseen_edge_pixels} rows of the {cfg.image_size} px image (kernels {cfg.conv_kernels}, strides "
              f"{cfg.conv_strides}); --conv-kernels 8,5 --conv-strides 4,2 reads all of a 48 px image", flush=True)
    replay = FrameReplay(s.buffer_size, (3, cfg.image_size, cfg.image_size), cfg.frame_stack,
                         goal_dim=cfg.goal_dim, spacing=s.frame_spacing, aux_dim=s.aux_rays)

    state = {"episodes": 0, "env_steps": 0, "wall_seconds": 0.0, "best_validation": -1.0}
    curves_path = out / "curves.csv"
    if resume:
        if not (out / "checkpoint.pt").exists():
            raise FileNotFoundError(f"{out}/checkpoint.pt: nothing to resume")
        ck = torch.load(out / "checkpoint.pt", map_location="cpu", weights_only=True)
        learner.online.load_state_dict(ck["online"])
        learner.target.load_state_dict(ck["target"])
        learner.optimizer.load_state_dict(ck["optimizer"])
        torch.set_rng_state(ck["torch_rng"])
        if "teacher_counts" in ck:
            learner.teacher_counts = ck["teacher_counts"].numpy().copy()
        for d, avg in learner.averages.items():  # an average the checkpoint lacks starts from the weights
            avg.load_state_dict(ck.get("averages", {}).get(str(d), ck["online"]))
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
    next_snapshot = s.snapshot_minutes * (1 + int(state["wall_seconds"] / 60 / s.snapshot_minutes)) \
        if s.snapshot_minutes > 0 else math.inf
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
            arena = arenas[ep % len(arenas)]
            env = envs[arena]
            obs, info = env.reset(seed=train_layout_seed(s.seed, ep))
            replay.start_episode(newest_frame(obs["image"]), obs["goal"])
            teacher = np.asarray(info["teacher_action"], dtype=np.int64)
            teacher_velocity = info.get("teacher_velocity")
            aux = info.get("rays")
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
                replay.add_step(action, teacher, reward, newest_frame(obs["image"]), obs["goal"], terminated, aux,
                                teacher_velocity)
                learner.count_teacher(teacher)
                teacher = np.asarray(info["teacher_action"], dtype=np.int64)
                teacher_velocity = info.get("teacher_velocity")
                aux = info.get("rays")
                ep_return += float(reward)
                ep_steps += 1
                state["env_steps"] += 1
                steps_since_start += 1
                if steps_since_start >= s.learning_starts and state["env_steps"] % s.train_frequency == 0:
                    for _ in range(s.gradient_steps):
                        need_next = learner.alpha(learner.grad_steps) > 0.0  # imitation alone reads no s'
                        batch = replay.sample(s.batch_size, rng, need_next, s.brake_lookahead)
                        last = learner.update(batch, rng)
                        losses.append((last["loss"], last["td"], last["imitation"]))
                now = time.monotonic()
                if now - t_start >= 60 * next_snapshot:
                    torch.save(learner.online.state_dict(), out / f"snapshot-{next_snapshot:g}.pt")
                    next_snapshot += s.snapshot_minutes
                if now - t_log >= s.log_every:
                    rate = (state["env_steps"] - steps_at_log) / (now - t_log)
                    t_log, steps_at_log = now, state["env_steps"]
                    if not quiet:
                        sr = np.mean(recent) if recent else float("nan")
                        print(f"ep {ep}/{s.episodes} | success({len(recent)}) {sr:.2f} | alpha {last['alpha']:.2f} "
                              f"| loss {last['loss']:.4f} | eps {eps:.2f} | {rate:.0f} steps/s | "
                              f"{state['env_steps']} steps | {(now - t_start) / 60:.1f} min"
                              + (f" | aux {last['aux']:.4f}" if "aux" in last else ""), flush=True)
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
    for d, avg in learner.averages.items():
        torch.save(avg.state_dict(), out / f"average-{d:g}.pt")
    write_record("finished" if stop_reason == "done" else f"stopped ({stop_reason})")
    plot_curves(curves_path, out / "curves.png", s.success_window)
    if not quiet:
        print(f"finished: {state['episodes']} episodes, {state['env_steps']} steps, {learner.grad_steps} updates "
              f"in {state['wall_seconds'] / 60:.1f} min ({stop_reason}); wrote {out}/policy.pt", flush=True)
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
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its checkpoint (its settings; flags given override; "
                             "the replay memory refills)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.add_argument("--preset", choices=sorted(PRESETS), default=None,
                        help="imitation-mirror-full: two runs of it side by side make models/npe.onnx (the default "
                             "of fly; export both with --mirror); imitation-mirror: models/npe_mirror.onnx; guided: "
                             "models/npe_guided.onnx; imitation: guided with "
                             "alpha 0 (models/npe_imitation.onnx); cpu: the defaults "
                             "(trained models/npe_v1.onnx, the first policy); memory: 4 frames 3 steps apart with the "
                             "memory teacher; paper: the authors' configuration (224x224, for a GPU)")
    add_settings_arguments(parser)


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    base = None
    if args.resume:
        record_path = out / "run.json"
        if not record_path.exists():
            print(f"error: {record_path} not found: nothing to resume", file=sys.stderr)
            return 2
        base = Settings(**json.loads(record_path.read_text())["settings"])
    s = settings_from_args(args, base)
    if s.method not in ("npe", "d3qn"):
        print(f"error: --method must be npe or d3qn, got {s.method}", file=sys.stderr)
        return 2
    command = "tello-npe " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[0].endswith(
        ("tello-npe", "__main__.py", "cli.py")) else " ".join(shlex.quote(a) for a in sys.argv)
    if args.resume:
        command = json.loads((out / "run.json").read_text())["command"]
    train(s, out, command, resume=args.resume, quiet=args.quiet)
    return 0
