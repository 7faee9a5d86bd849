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


def load_onnx_member(path: str | Path, net: torch.nn.Module, seed: int) -> int:
    """Load member `seed` modulo the members into `net` (shapes must match: the same NetworkConfig); its index."""
    members = onnx_members(path)
    k = seed % len(members)
    state = net.state_dict()
    weights = members[k]
    missing = sorted(set(state) - set(weights))
    if missing:
        raise ValueError(f"{path}: member {k} lacks {missing[0]} (a network of another shape?)")
    for name, value in state.items():
        if tuple(weights[name].shape) != tuple(value.shape):
            raise ValueError(f"{path}: member {k}'s {name} is {tuple(weights[name].shape)}, this network's "
                             f"{tuple(value.shape)}: train with the settings that made it")
    net.load_state_dict({n: torch.from_numpy(np.array(weights[n])) for n in state})
    return k
