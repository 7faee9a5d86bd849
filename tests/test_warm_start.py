"""Starting a run from an exported policy (`init_from`), and the training world's surprise boxes."""

from pathlib import Path

import numpy as np
import pytest
import torch

from tello_npe.learn.network import NetworkConfig, QNetwork
from tello_npe.learn.train import Settings
from tello_npe.learn.warm_start import load_onnx_member, onnx_members

MODELS = Path(__file__).resolve().parents[1] / "models"


def _small() -> QNetwork:
    return QNetwork(NetworkConfig(image_size=48, frame_stack=2, conv_channels=(8, 8), conv_kernels=(8, 5),
                                  conv_strides=(4, 2), goal_hidden=8, hidden=(16,)))


def test_an_exported_network_loads_back_weight_for_weight(tmp_path):
    torch.manual_seed(0)
    net = _small().eval()
    image, goal = torch.zeros(1, 6, 48, 48), torch.zeros(1, 2)
    torch.onnx.export(net, (image, goal), tmp_path / "n.onnx", input_names=["image", "goal"], dynamo=False)
    fresh = _small()
    assert load_onnx_member(tmp_path / "n.onnx", fresh, seed=7) == 0
    for (name, a), b in zip(net.state_dict().items(), fresh.state_dict().values()):
        assert torch.equal(a, b), name


def test_members_of_the_shipped_ensemble_by_seed():
    path = MODELS / "npe_nominal.onnx"
    members = onnx_members(path)
    assert len(members) == 2
    a, b = QNetwork(Settings().network_config()), QNetwork(Settings().network_config())
    assert load_onnx_member(path, a, seed=2) == 0 and load_onnx_member(path, b, seed=3) == 1
    assert not torch.equal(a.state_dict()["encoder.0.weight"], b.state_dict()["encoder.0.weight"])


def test_a_network_of_another_shape_is_refused(tmp_path):
    with pytest.raises(ValueError, match="train with the settings that made it"):
        load_onnx_member(MODELS / "npe_nominal.onnx", _small(), seed=0)


def test_training_episodes_meet_surprise_boxes():
    from sim.envs import TelloNPEEnv

    env = TelloNPEEnv("lab", image_size=16, frame_stack=1, surprise=2)
    counts = []
    for seed in range(12):
        env.reset(seed=seed)
        obstacles = env.twin.layout.obstacles
        counts.append(sum(getattr(o, "kind", "") == "surprise" for o in obstacles))
        assert len(obstacles) - counts[-1] == 3  # the lab's own boxes are all there
        assert env.arena.is_feasible(env.twin.layout)
    env.close()
    assert set(counts) == {0, 1, 2}
    again = TelloNPEEnv("lab", image_size=16, frame_stack=1, surprise=2)
    again.reset(seed=11)
    assert sum(getattr(o, "kind", "") == "surprise" for o in again.twin.layout.obstacles) == counts[11]  # seeded
    again.close()
