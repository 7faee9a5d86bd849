"""Starting a run from an exported policy (`init_from`), and the training world's surprise boxes."""

from pathlib import Path

import numpy as np
import pytest
import torch

from tello_npe.learn.network import NetworkConfig, QNetwork
from tello_npe.learn.train import Settings
from tello_npe.learn.warm_start import load_onnx_member, onnx_members, widen_first_conv

MODELS = Path(__file__).resolve().parents[1] / "models"


def _small(frame_stack: int = 2) -> QNetwork:
    return QNetwork(NetworkConfig(image_size=48, frame_stack=frame_stack, conv_channels=(8, 8), conv_kernels=(8, 5),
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


def _export(net: QNetwork, path: Path, frame_stack: int) -> None:
    image, goal = torch.zeros(1, 3 * frame_stack, 48, 48), torch.zeros(1, 2)
    torch.onnx.export(net.eval(), (image, goal), path, input_names=["image", "goal"], dynamo=False)


def test_a_deeper_stack_starts_as_the_exported_network_on_its_newest_frames(tmp_path):
    torch.manual_seed(1)
    shallow = _small(frame_stack=2)
    _export(shallow, tmp_path / "n.onnx", 2)
    deep = _small(frame_stack=4)
    with pytest.raises(ValueError, match="encoder.0.weight"):  # not without being asked
        load_onnx_member(tmp_path / "n.onnx", deep, seed=0)
    load_onnx_member(tmp_path / "n.onnx", deep, seed=0, widen_frames=True)
    newest = torch.randint(0, 256, (3, 6, 48, 48), dtype=torch.uint8)
    older = torch.randint(0, 256, (3, 6, 48, 48), dtype=torch.uint8)
    goal = torch.randn(3, 2)
    with torch.no_grad():
        want = shallow(newest, goal)
        got = deep.eval()(torch.cat([older, newest], dim=1), goal)  # oldest first: the old frames lead
        changed = deep(torch.cat([newest, newest], dim=1), goal)
    for w, g in zip(want, got):
        assert torch.allclose(w, g, atol=1e-5)
    for w, c in zip(want, changed):  # the network reads the newest frames where the exported one read its own
        assert torch.allclose(w, c, atol=1e-5)
    assert not torch.any(deep.state_dict()["encoder.0.weight"][:, :6])  # older frames start unweighted


def test_widening_refuses_what_is_not_a_deeper_stack_of_colour_frames():
    w = np.ones((4, 6, 3, 3), dtype=np.float32)
    assert widen_first_conv(w, 12)[:, 6:].sum() == w.sum()
    for bad in (6, 3, 8):
        with pytest.raises(ValueError, match="3 channels a frame"):
            widen_first_conv(w, bad)


def test_a_deeper_stack_at_another_interval_is_refused_before_training(tmp_path):
    import shutil

    from tello_npe.learn.train import ConfigError, _deeper_stack_than

    shutil.copy(MODELS / "npe.json", tmp_path / "m.json")  # 4 frames 0.9 s apart
    assert _deeper_stack_than(tmp_path / "m.onnx", Settings(frame_stack=6, frame_spacing=3)) == 4
    assert _deeper_stack_than(tmp_path / "m.onnx", Settings(frame_stack=4, frame_spacing=3)) == 0
    with pytest.raises(ConfigError, match="frame_interval"):
        _deeper_stack_than(tmp_path / "m.onnx", Settings(frame_stack=6, frame_spacing=5))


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
