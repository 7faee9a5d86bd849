"""The left-right mirror of an observation and of the actions it calls for.

The twin is symmetric under the reflection y -> -y of the body frame: the
camera image flips left to right, every bearing of the goal changes sign, the
lateral velocity changes sign and the forward one does not. The teacher's
choices follow the same symmetry (its escape side is the side of the line
to the goal that the drone is on). So every stored transition is also a
valid transition of the mirrored scene, for free:

- training (`Settings.mirror_augment`): each sampled transition is mirrored
  with that probability (`mirror_batch`);
- export (`tello-npe export --mirror`): the graph averages the network's
  Q-values on the observation and, mapped back, on its mirror (`MirroredQ`),
  a two-member ensemble from one network.

Levels are symmetric about hover (`actions.LEVELS` = -1, -0.5, 0, 0.5, 1),
so mirroring a lateral level index i gives n_levels - 1 - i.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from tello_npe import actions
from tello_npe.policy.runtime import HEAD_NAMES

LATERAL = HEAD_NAMES.index("lateral")
BEARINGS = slice(1, None, 2)
"""The bearings in the goal features: [distance / scale, bearing / pi] per stacked time."""

if tuple(-v for v in reversed(actions.LEVELS)) != tuple(actions.LEVELS):
    raise ImportError(f"tello_npe.learn.mirror needs levels symmetric about hover, got {actions.LEVELS}")


def mirror_batch(batch, mask: np.ndarray):
    """The batch with the samples where `mask` is True replaced by their mirror images (a new Batch).

    Images (B, C, S, S) flip along the width; every bearing of the goal changes sign; the lateral level of the
    agent's and the teacher's actions becomes n_levels - 1 - level; the teacher's lateral velocity changes
    sign. Reward and termination are unchanged: the mirrored scene is as far from the goal and as close to the
    obstacles.
    """
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        return batch
    n_levels = len(actions.LEVELS)

    def images(x):
        if len(x) != len(mask):  # s' not sampled (imitation alone needs no s')
            return x
        x = x.copy()
        x[mask] = x[mask][..., ::-1]
        return x

    def goals(g):
        if len(g) != len(mask):
            return g
        g = g.copy()
        g[np.ix_(mask, np.arange(g.shape[1])[BEARINGS])] *= -1.0
        return g

    def levels(a):
        a = a.copy()
        a[mask, LATERAL] = n_levels - 1 - a[mask, LATERAL]
        return a

    changes = dict(obs_image=images(batch.obs_image), next_image=images(batch.next_image),
                   obs_goal=goals(batch.obs_goal), next_goal=goals(batch.next_goal),
                   action=levels(batch.action), teacher=levels(batch.teacher))
    if batch.teacher_velocity is not None:
        v = batch.teacher_velocity.copy()
        v[mask, LATERAL] = -v[mask, LATERAL]
        changes["teacher_velocity"] = v
    return dataclasses.replace(batch, **changes)


class MirroredQ(torch.nn.Module):
    """A Q-network averaged with itself on the mirrored observation, mapped back (same inputs and outputs)."""

    def __init__(self, net: torch.nn.Module):
        super().__init__()
        self.net = net
        self.config = net.config
        sign = torch.ones(net.config.goal_dim)
        sign[BEARINGS] = -1.0
        self.register_buffer("goal_sign", sign)

    def forward(self, image: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, ...]:
        # one pass over a batch of both views: cheaper in flight than two passes of one
        n = image.shape[0]
        both = self.net(torch.cat([image, torch.flip(image, dims=[-1])]), torch.cat([goal, goal * self.goal_sign]))
        return tuple((q[:n] + (torch.flip(q[n:], dims=[-1]) if h == LATERAL else q[n:])) / 2.0
                     for h, q in enumerate(both))
