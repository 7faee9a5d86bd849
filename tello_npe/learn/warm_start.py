"""Start a training run from an exported policy: its ONNX weights back into a QNetwork.

`tello-npe export` writes a network's weights as the graph's initialisers,
named after the torch module that held them: `encoder.0.weight` for one
network, `net.members.K.encoder.0.weight` for member K of an ensemble, under
`net.` when the graph is mirrored. Reading them back needs no torch.onnx.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import torch


def onnx_members(path: str | Path) -> list[dict[str, np.ndarray]]:
    """The state dicts (parameter name -> array) of each network in an exported graph, member order."""
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(path))
    members: dict[int, dict[str, np.ndarray]] = {}
    for init in model.graph.initializer:
        name = init.name
        m = re.match(r"^(?:net\.)?members\.(\d+)\.(.+)$", name)
        if m:
            members.setdefault(int(m.group(1)), {})[m.group(2)] = numpy_helper.to_array(init)
        elif re.match(r"^(?:net\.)?(encoder|goal|trunk|heads)\.", name):
            members.setdefault(0, {})[name.removeprefix("net.")] = numpy_helper.to_array(init)
    if not members:
        raise ValueError(f"{path}: no network weights among the graph's initialisers")
    return [members[k] for k in sorted(members)]


def widen_first_conv(weight: np.ndarray, in_channels: int) -> np.ndarray:
    """A first-conv weight for a deeper frame stack that computes what `weight` computed.

    The stack is oldest first, 3 channels a frame (tello_npe.observation.StepStack), so the source's frames
    are the newest ones of the deeper stack: their kernels go on the last channels and the older frames'
    kernels start at zero. The network's output is unchanged until training gives those frames a weight.
    """
    out_c, src_c, kh, kw = weight.shape
    if in_channels <= src_c or (in_channels - src_c) % 3 or src_c % 3:
        raise ValueError(f"cannot widen a first convolution of {src_c} input channels to {in_channels}: "
                         "both must be 3 channels a frame, the new stack deeper")
    wide = np.zeros((out_c, in_channels, kh, kw), dtype=weight.dtype)
    wide[:, in_channels - src_c:] = weight
    return wide


def load_onnx_member(path: str | Path, net: torch.nn.Module, seed: int, widen_frames: bool = False) -> int:
    """Load member `seed` modulo the members into `net` (shapes must match: the same NetworkConfig); its index.

    widen_frames: `net` may stack more frames than the exported network (the same spacing: the caller
    checks); the first convolution is widened by widen_first_conv, every other shape must match.
    """
    members = onnx_members(path)
    k = seed % len(members)
    state = net.state_dict()
    weights = dict(members[k])
    missing = sorted(set(state) - set(weights))
    if missing:
        raise ValueError(f"{path}: member {k} lacks {missing[0]} (a network of another shape?)")
    first_conv = "encoder.0.weight"
    if widen_frames and first_conv in state and weights[first_conv].shape[1] < state[first_conv].shape[1]:
        weights[first_conv] = widen_first_conv(weights[first_conv], state[first_conv].shape[1])
    for name, value in state.items():
        if tuple(weights[name].shape) != tuple(value.shape):
            raise ValueError(f"{path}: member {k}'s {name} is {tuple(weights[name].shape)}, this network's "
                             f"{tuple(value.shape)}: train with the settings that made it")
    net.load_state_dict({n: torch.from_numpy(np.array(weights[n])) for n in state})
    return k
