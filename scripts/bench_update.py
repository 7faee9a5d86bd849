"""Time one imitation update of the Q-network, part by part, as the training loop runs it and as it ran before.

    python scripts/bench_update.py [--batch 32] [--image 48] [--updates 300]

Prints milliseconds per update for forward, backward, gradient clipping and the Adam step, for four layouts:
NCHW weights with the default Adam (the code before the seventh round), the fused Adam with foreach clipping,
channels-last weights and inputs on top (what `Learner` does by default), and that with the passes in
bfloat16 (`Learner` with `--bf16`: torch.autocast on the CPU). One thread, like a training run; run it on an
idle machine (docs/lab-notes/training-rounds.md, "Seventh round" and "Eighth round").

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
                 bf16: bool = False) -> dict[str, float]:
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
    return {k: v / updates * 1e3 for k, v in totals.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--image", type=int, default=48)
    parser.add_argument("--stack", type=int, default=4)
    parser.add_argument("--updates", type=int, default=300)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = NetworkConfig(image_size=args.image, frame_stack=args.stack)
    image = torch.rand(args.batch, cfg.in_channels, args.image, args.image) * 255.0
    goal, target = torch.rand(args.batch, 2), torch.randint(0, cfg.n_levels, (args.batch,))
    rows = []
    for name, fused, channels_last, bf16 in (("NCHW, Adam default", False, False, False),
                                             ("NCHW, fused Adam", True, False, False),
                                             ("channels-last, fused Adam (Learner)", True, True, False),
                                             ("same, bfloat16 passes (Learner --bf16)", True, True, True)):
        net = QNetwork(cfg)
        x = image
        if channels_last:
            net, x = net.to(memory_format=torch.channels_last), image.contiguous(memory_format=torch.channels_last)
        opt = torch.optim.Adam(net.parameters(), lr=1e-4, fused=fused)
        rows.append((name, time_updates(net, opt, x, goal, target, args.updates, foreach_clip=fused, bf16=bf16)))
    print(f"batch {args.batch}, {args.image} px x {args.stack} frames, 1 thread, ms per update")
    print(f"{'':40s} forward backward   clip   adam    sum")
    for name, t in rows:
        print(f"{name:40s} {t['forward']:7.2f} {t['backward']:8.2f} {t['clip']:6.2f} {t['adam']:6.2f} "
              f"{sum(t.values()):6.2f}")


if __name__ == "__main__":
    main()
