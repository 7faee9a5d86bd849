"""How well can the Q-network learn the teacher's labels from its observation? A supervised probe.

Training mixes imitation with RL and the student's own trajectories; this takes RL out. It collects
frames and teacher labels along perturbed teacher trajectories once, then fits the network's imitation
loss (cross-entropy of Q / 0.2, as every recipe since the memory teacher's trains) for a fixed wall time and prints, on
held-out episodes, the recall of each teacher level per head. That answers "is the label predictable
from 4 frames 0.9 s apart and the goal vector?" for an encoder, an image size or a label, at equal compute.

    python scripts/label_fit.py collect --arena complex --steps 20000 --seed 1 --out /tmp/c1.npz
    python scripts/label_fit.py collect --arena complex --steps 20000 --seed 2 --out /tmp/c2.npz
    python scripts/label_fit.py fit /tmp/c1.npz /tmp/c2.npz --minutes 4
    python scripts/label_fit.py fit /tmp/c1.npz /tmp/c2.npz --minutes 4 --label all-seeing --image-size 96

Frames are collected at 96 px and shrunk (INTER_AREA) for smaller inputs, so sizes compare on the
same renders. Levels: index 0..4 = -1, -0.5, 0, +0.5, +1 of max speed (forward 4 = full speed ahead).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from tello_npe.apf import ESCAPE_SIDES

STACK, SPACING = 4, 3  # the shipped recipe's observation: t, t-3, t-6, t-9 steps


def collect(args: argparse.Namespace) -> None:
    from sim.envs import TelloNPEEnv
    from tello_npe.apf import apf_action

    env = TelloNPEEnv(arena=args.arena, image_size=args.size, frame_stack=STACK, frame_spacing=SPACING,
                      max_steps=200, teacher_view_deg=35, teacher_memory=True, teacher_escape=args.teacher_escape)
    all_seeing = dataclasses.replace(env.apf_params, view_half_angle=None)
    rng = np.random.default_rng(args.seed)
    n, size = args.steps, args.size
    frames = np.zeros((n, 3, size, size), np.uint8)
    goals = np.zeros((n, 2), np.float32)
    memory_labels = np.zeros((n, 2), np.int64)
    all_labels = np.zeros((n, 2), np.int64)
    episode = np.zeros(n, np.int64)
    k = ep = 0
    while k < n:
        obs, info = env.reset(seed=args.seed * 100_000 + ep)
        p_noise = rng.uniform(0.0, 0.4)  # per episode: from clean teacher flights to sloppy ones near obstacles
        while k < n:
            frames[k], goals[k], memory_labels[k], episode[k] = obs["image"][-3:], obs["goal"], info["teacher_action"], ep
            g = env.twin.layout.goal.position
            all_labels[k] = apf_action(env.twin.position[:2], env.twin.yaw, g[:2], env.twin.layout.obstacles,
                                       env.max_speed, all_seeing)
            action = memory_labels[k].copy()
            if rng.random() < p_noise:
                action[0] = rng.integers(3, 5)  # keep going: the student's typical error
            if rng.random() < p_noise:
                action[1] = rng.integers(0, 5)
            k += 1
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        ep += 1
    env.close()
    np.savez(args.out, frames=frames, goals=goals, memory=memory_labels, all_seeing=all_labels, episode=episode)
    print(f"{args.out}: {n} steps, {ep} episodes; forward levels (memory teacher) {np.bincount(memory_labels[:, 0], minlength=5)}")


def fit(args: argparse.Namespace) -> None:
    import cv2
    import torch
    import torch.nn.functional as F

    from tello_npe.learn.network import NetworkConfig, QNetwork
    from tello_npe.learn.memory import augment_torch

    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    size = args.image_size
    key = {"memory": "memory", "all-seeing": "all_seeing"}[args.label]
    parts = []
    for i, path in enumerate(args.data):
        d = np.load(path)
        frames = d["frames"]
        if frames.shape[-1] != size:
            frames = np.stack([cv2.resize(f.transpose(1, 2, 0), (size, size), interpolation=cv2.INTER_AREA)
                               .transpose(2, 0, 1) for f in frames])
        parts.append((frames, d["goals"], d[key], d["episode"] + 1_000_000 * i))
    frames, goals, labels, episode = (np.concatenate([p[j] for p in parts]) for j in range(4))
    # stack indices within each episode, oldest first, the first frame repeated (like FrameStack)
    first = np.zeros(len(episode), np.int64)
    for i in range(1, len(episode)):
        first[i] = first[i - 1] if episode[i] == episode[i - 1] else i
    index = np.stack([np.maximum(np.arange(len(episode)) - j * SPACING, first) for j in reversed(range(STACK))], 1)
    held_out = np.isin(episode, np.unique(episode)[::5])  # every fifth episode
    train_ix, test_ix = np.where(~held_out)[0], np.where(held_out)[0]

    ints = lambda s: tuple(int(v) for v in s.split(","))  # noqa: E731
    net = QNetwork(NetworkConfig(image_size=size, frame_stack=STACK, conv_channels=ints(args.conv_channels),
                                 conv_kernels=ints(args.conv_kernels), conv_strides=ints(args.conv_strides)))
    opt = torch.optim.Adam(net.parameters(), lr=args.learning_rate)
    weight = None
    if args.balance:
        freq = (np.bincount(labels[train_ix, 0], minlength=5) + 1.0)
        freq /= freq.sum()
        w = freq ** -args.balance
        weight = torch.as_tensor(w / (freq * w).sum(), dtype=torch.float32)

    def batch(ix):
        x = torch.from_numpy(frames[index[ix]].reshape(len(ix), STACK * 3, size, size))
        return x, torch.from_numpy(goals[ix]), torch.from_numpy(labels[ix])

    rng = np.random.default_rng(args.seed)
    t0, updates = time.monotonic(), 0
    while time.monotonic() - t0 < 60 * args.minutes:
        x, g, y = batch(rng.choice(train_ix, args.batch_size))
        q = net(augment_torch(x, STACK, (0.7, 1.3), 5.0), g)
        loss = F.cross_entropy(q[0] / 0.2, y[:, 0], weight=weight) + F.cross_entropy(q[1] / 0.2, y[:, 1])
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
        opt.step()
        updates += 1
    net.eval()
    predicted = []
    with torch.no_grad():
        for i in range(0, len(test_ix), 256):
            x, g, _ = batch(test_ix[i:i + 256])
            q = net(x, g)
            predicted.append(torch.stack([q[0].argmax(1), q[1].argmax(1)], 1).numpy())
    predicted, truth = np.concatenate(predicted), labels[test_ix]
    print(f"{args.label} labels, {size} px, conv {args.conv_channels}/{args.conv_kernels}/{args.conv_strides}, "
          f"balance {args.balance}: {updates} updates of {args.batch_size} in {args.minutes:g} min; "
          f"held out {len(test_ix)} steps")
    for head, name in enumerate(("forward", "lateral")):
        recall = ["  -  " if not (truth[:, head] == k).any() else
                  f"{(predicted[truth[:, head] == k, head] == k).mean():.2f} " for k in range(5)]
        print(f"  {name:8s} recall per level 0..4: {' '.join(recall)} accuracy {(predicted[:, head] == truth[:, head]).mean():.3f}"
              f"  (levels held out: {np.bincount(truth[:, head], minlength=5)})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    c = sub.add_parser("collect", help="frames and labels along perturbed teacher flights")
    c.add_argument("--arena", default="complex")
    c.add_argument("--steps", type=int, default=20_000)
    c.add_argument("--seed", type=int, default=1)
    c.add_argument("--size", type=int, default=96, help="render size; fit shrinks to --image-size")
    c.add_argument("--teacher-escape", choices=list(ESCAPE_SIDES), default="goal")
    c.add_argument("--out", required=True)
    f = sub.add_parser("fit", help="supervised fit for a wall time, then held-out recall per level")
    f.add_argument("data", nargs="+")
    f.add_argument("--label", choices=["memory", "all-seeing"], default="memory")
    f.add_argument("--image-size", type=int, default=48)
    f.add_argument("--conv-channels", default="32,64")
    f.add_argument("--conv-kernels", default="8,4")
    f.add_argument("--conv-strides", default="4,3")
    f.add_argument("--balance", type=float, default=0.0)
    f.add_argument("--learning-rate", type=float, default=3e-4)
    f.add_argument("--batch-size", type=int, default=64)
    f.add_argument("--minutes", type=float, default=4.0)
    f.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    collect(args) if args.command == "collect" else fit(args)


if __name__ == "__main__":
    main()
