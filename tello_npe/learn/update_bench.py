"""`tello-npe bench update`: one imitation update of the Q-network, part by part, as the training loop runs it.

    tello-npe bench update [--batch 32] [--image 48] [--updates 300]

Prints milliseconds per update for forward, backward, gradient clipping and the Adam step, for four layouts:
NCHW weights with the default Adam, the fused Adam with foreach clipping, channels-last weights and inputs on
top (what `Learner` does), and that with the passes in bfloat16 (`bf16 = true`: torch.autocast on the CPU).
One thread, like a training run; run it on an idle machine.

bfloat16 pays only on a CPU with AMX (or AVX-512 BF16): there it was 13% faster at 48 px. On an AVX2 CPU
without them (the AMD EPYC this project trains on now) it is emulated: 62 ms per update against 10.1 ms in
float32, 6x slower. Hence `bf16 = false` in the shipped recipe.
"""

from __future__ import annotations

import argparse
import time

import torch
import torch.nn.functional as F

from tello_npe.learn.network import NetworkConfig, QNetwork


def time_updates(net, optimizer, image, goal, target, updates: int, foreach_clip: bool,
                 bf16: bool = False, per_update: list | None = None) -> dict[str, float]:
    """Mean ms per update of each part; `per_update` (if given) collects each update's total in ms."""
    totals = dict.fromkeys(("forward", "backward", "clip", "adam"), 0.0)
    for i in range(updates + 30):  # the first 30 warm the allocator and oneDNN's kernel choice
        t0 = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            qs = net(image, goal)
        loss = sum(F.cross_entropy(q.float() / 0.2, target) for q in qs)
        t1 = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        t2 = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0, foreach=foreach_clip)
        t3 = time.perf_counter()
        optimizer.step()
        t4 = time.perf_counter()
        if i >= 30:
            for k, dt in zip(totals, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                totals[k] += dt
            if per_update is not None:
                per_update.append((t4 - t0) * 1e3)
    return {k: v / updates * 1e3 for k, v in totals.items()}


LAYOUTS = (("NCHW, Adam default", False, False, False),
           ("NCHW, fused Adam", True, False, False),
           ("channels-last, fused Adam (Learner)", True, True, False),
           ("same, bfloat16 passes (bf16 = true)", True, True, True))
"""(name, fused Adam and foreach clipping, channels-last, bfloat16)"""


def measure(batch: int = 32, image_size: int = 48, stack: int = 4, updates: int = 300,
            layouts=LAYOUTS) -> list[tuple[str, dict[str, float], list[float]]]:
    """(layout, mean ms per part, each update's ms) for each layout, one thread."""
    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = NetworkConfig(image_size=image_size, frame_stack=stack)
    image = torch.rand(batch, cfg.in_channels, image_size, image_size) * 255.0
    goal, target = torch.rand(batch, 2), torch.randint(0, cfg.n_levels, (batch,))
    rows = []
    for name, fused, channels_last, bf16 in layouts:
        net = QNetwork(cfg)
        x = image
        if channels_last:
            net, x = net.to(memory_format=torch.channels_last), image.contiguous(memory_format=torch.channels_last)
        opt = torch.optim.Adam(net.parameters(), lr=1e-4, fused=fused)
        each: list[float] = []
        rows.append((name, time_updates(net, opt, x, goal, target, updates, foreach_clip=fused, bf16=bf16,
                                        per_update=each), each))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tello-npe bench update", description=__doc__.split("\n")[0])
    parser.add_argument("--batch", type=int, default=32, help="transitions per update")
    parser.add_argument("--image", type=int, default=48, help="image side, px")
    parser.add_argument("--stack", type=int, default=4, help="frames stacked")
    parser.add_argument("--updates", type=int, default=300, help="updates timed per layout")
    args = parser.parse_args(argv)
    rows = measure(args.batch, args.image, args.stack, args.updates)
    print(f"batch {args.batch}, {args.image} px x {args.stack} frames, 1 thread, ms per update")
    print(f"{'':40s} forward backward   clip   adam    sum")
    for name, t, _ in rows:
        print(f"{name:40s} {t['forward']:7.2f} {t['backward']:8.2f} {t['clip']:6.2f} {t['adam']:6.2f} "
              f"{sum(t.values()):6.2f}")
    return 0
