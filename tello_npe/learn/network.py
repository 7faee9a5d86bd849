"""The dual-input dueling Q-network of NPE-DRL (REFERENCE.md §1).

Two inputs, two heads:

    image (N, stack*3, S, S) uint8 -> /255 -> conv encoder ----------+
                                                                     +-> trunk -> per head: V + A - mean(A)
    goal  (N, 2) float32 -> dense + ReLU ----------------------------+

The heads are forward velocity and lateral velocity, each over the five
levels of `tello_npe.actions.LEVELS`. The image arrives as raw uint8 (what the
frame stack holds) and is scaled to [0, 1] inside the network, so the ONNX
export takes exactly what the flight's observation code produces. Float input
(e.g. an augmented batch in 0..255 units) goes through the same scaling.

`NetworkConfig.paper(...)` is the authors' layout: 224x224x4 input, two conv
layers (32 filters, 8x8 stride 4; 64 filters, 4x4 stride 3), a 64-unit goal
layer, 20,800 concatenated features, two 256-unit layers. The shipped
recipe keeps the same shape of network at a smaller input, 48 px, with an
encoder that reads all of it (see docs/lab-notes/training-rounds.md for the
measurements behind it).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

HEADS = ("forward", "lateral")
"""Names of the two action heads, in output order."""

LEGACY_KEYS = ("aux_outputs",)
"""Keys of older records that `NetworkConfig.from_dict` drops: aux_outputs sized a training-only depth head
(deleted: no gain), never part of the exported graph; `tello-npe export` leaves its weights out."""


@dataclass(frozen=True)
class NetworkConfig:
    """Shape of the Q-network. Saved in checkpoints and model cards."""

    image_size: int = 64
    """side S of the square input frames, pixels"""
    frame_stack: int = 4
    """frames stacked along channels (each RGB), oldest first"""
    conv_channels: tuple[int, ...] = (32, 64)
    """output channels of each conv layer"""
    conv_kernels: tuple[int, ...] = (8, 4)
    """kernel size of each conv layer"""
    conv_strides: tuple[int, ...] = (4, 3)
    """stride of each conv layer"""
    goal_hidden: int = 64
    """units of the dense layer the goal vector goes through"""
    hidden: tuple[int, ...] = (256, 256)
    """units of the shared layers after the concatenation"""
    goal_dim: int = 2
    """length of the goal feature vector (distance, bearing)"""
    n_levels: int = 5
    """discrete levels per head"""
    n_heads: int = 2
    """action heads (forward, lateral)"""

    def __post_init__(self) -> None:
        if not (len(self.conv_channels) == len(self.conv_kernels) == len(self.conv_strides)):
            raise ValueError(
                "NetworkConfig: conv_channels, conv_kernels and conv_strides must have the same length, "
                f"got {len(self.conv_channels)}, {len(self.conv_kernels)}, {len(self.conv_strides)}"
            )
        if self.image_size < 8 or self.frame_stack < 1:
            raise ValueError(f"NetworkConfig: image_size {self.image_size} / frame_stack {self.frame_stack} too small")

    @property
    def in_channels(self) -> int:
        return 3 * self.frame_stack

    @property
    def unseen_edge_pixels(self) -> int:
        """Columns at the right edge of the image (and rows at the bottom) that no output of the convolutions reads.

        The layers have no padding, so each drops the last (size - kernel) % stride positions of its input. The
        48 px encoder of the paper's layout (kernels 8, 4; strides 4, 3) ends at pixel 43: the right 4 columns, 6
        degrees of the 70-degree view, are never seen (docs/lab-notes/training-rounds.md, ninth round). Kernels 8, 5
        with strides 4, 2 (the shipped recipe's) see all.
        """
        size = self.image_size
        for k, s in zip(self.conv_kernels, self.conv_strides):
            size = (size - k) // s + 1
        last = size - 1  # the last output position of the top layer, mapped back to the pixel it ends on
        for k, s in reversed(list(zip(self.conv_kernels, self.conv_strides))):
            last = last * s + k - 1
        return self.image_size - 1 - last

    @classmethod
    def paper(cls, **overrides) -> "NetworkConfig":
        """The authors' configuration: 224x224, 4 frames (20,800 features)."""
        return cls(**{"image_size": 224, "frame_stack": 4, **overrides})

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "NetworkConfig":
        d = {k: v for k, v in d.items() if k not in LEGACY_KEYS}
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"NetworkConfig: unknown keys {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


class DuelingHead(nn.Module):
    """Q(s, .) = V(s) + A(s, .) - mean A(s, .) for one head."""

    def __init__(self, features: int, n_levels: int):
        super().__init__()
        self.value = nn.Linear(features, 1)
        self.advantage = nn.Linear(features, n_levels)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        a = self.advantage(h)
        return self.value(h) + a - a.mean(dim=1, keepdim=True)


class QNetwork(nn.Module):
    """Dual-input dueling Q-network; `forward` returns one (N, n_levels) tensor per head."""

    def __init__(self, config: NetworkConfig = NetworkConfig()):
        super().__init__()
        self.config = config
        layers: list[nn.Module] = []
        c_in = config.in_channels
        for c_out, k, s in zip(config.conv_channels, config.conv_kernels, config.conv_strides):
            layers += [nn.Conv2d(c_in, c_out, kernel_size=k, stride=s), nn.ReLU()]
            c_in = c_out
        layers.append(nn.Flatten())
        self.encoder = nn.Sequential(*layers)
        with torch.no_grad():
            dummy = torch.zeros(1, config.in_channels, config.image_size, config.image_size)
            n_image = self.encoder(dummy).shape[1]
        if n_image == 0:
            raise ValueError(f"NetworkConfig: image_size {config.image_size} too small for the conv layers")
        self.image_features = int(n_image)
        self.goal = nn.Sequential(nn.Linear(config.goal_dim, config.goal_hidden), nn.ReLU())
        trunk: list[nn.Module] = []
        f_in = self.image_features + config.goal_hidden
        self.concat_features = f_in
        for units in config.hidden:
            trunk += [nn.Linear(f_in, units), nn.ReLU()]
            f_in = units
        self.trunk = nn.Sequential(*trunk)
        self.heads = nn.ModuleList(DuelingHead(f_in, config.n_levels) for _ in range(config.n_heads))

    def forward(self, image: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, ...]:
        x = image.to(torch.float32) * (1.0 / 255.0)
        h = self.trunk(torch.cat([self.encoder(x), self.goal(goal.to(torch.float32))], dim=1))
        return tuple(head(h) for head in self.heads)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
