"""The left-right mirror (tello_npe.learn.mirror): the teacher's symmetry it rests on, the batch, the graph."""

import math

import numpy as np
import pytest
import torch

from tello_npe.apf import APFParams, apf_velocity, in_view
from tello_npe.arena import Box, Cylinder
from tello_npe.geometry import nearest_obstacle
from tello_npe.learn.mirror import LATERAL, MirroredQ, mirror_batch
from tello_npe.learn.network import NetworkConfig, QNetwork
from tello_npe.learn.memory import Batch

def _mirror_obstacle(o):
    if isinstance(o, Box):
        return Box(o.x, -o.y, o.size, -o.yaw)
    return Cylinder(o.x, -o.y, o.radius, o.height)


@pytest.mark.parametrize("rule", ["drone", "goal"])
@pytest.mark.parametrize("view", [None, math.radians(35)])
def test_the_teacher_is_mirror_symmetric(rule, view):
    """Reflect the world through y = 0: the teacher's body velocity keeps vx and negates vy.

    This is what makes a mirrored transition a valid one, labels included: the attraction, the repulsion,
    the escape side of either rule and the camera's view all reflect. Exact ties (a drone on the line from
    an obstacle to the goal) break to one side, so the scenes are drawn from continuous distributions,
    which never hit them.
    """
    rng = np.random.default_rng(0)
    params = APFParams(tangential_gain=1.0, safety_margin=0.4, escape_side=rule, view_half_angle=view)
    checked = 0
    for _ in range(300):
        x, y, gx, gy, ox, oy = rng.uniform(-3, 3, 6)
        yaw, oyaw = rng.uniform(-math.pi, math.pi, 2)
        obstacles = [Box(ox, oy, (0.8, 0.5, 1.5), oyaw), Cylinder(-ox, oy + 1.0, 0.3, 2.0)]
        if nearest_obstacle((x, y), obstacles)[2] <= 0.0:
            continue  # inside an obstacle: no direction to be repelled along
        mirrored = [_mirror_obstacle(o) for o in obstacles]
        vx, vy = apf_velocity((x, y), yaw, (gx, gy), obstacles, params)
        mx, my = apf_velocity((x, -y), -yaw, (gx, -gy), mirrored, params)
        assert mx == pytest.approx(vx, abs=1e-6)
        assert my == pytest.approx(-vy, abs=1e-6)
        if view is not None:
            assert in_view((x, y), yaw, obstacles, view) == in_view((x, -y), -yaw, mirrored, view)
        checked += 1
    assert checked > 200


def _batch(n=4, channels=6, size=5, seed=0):
    rng = np.random.default_rng(seed)
    return Batch(obs_image=rng.integers(0, 256, (n, channels, size, size), dtype=np.uint8),
                 obs_goal=rng.normal(size=(n, 2)).astype(np.float32),
                 action=rng.integers(0, 5, (n, 2)), teacher=rng.integers(0, 5, (n, 2)),
                 reward=rng.normal(size=n).astype(np.float32),
                 next_image=rng.integers(0, 256, (n, channels, size, size), dtype=np.uint8),
                 next_goal=rng.normal(size=(n, 2)).astype(np.float32),
                 terminated=np.zeros(n, np.float32), positions=np.arange(n),
                 teacher_velocity=rng.uniform(-1, 1, (n, 2)).astype(np.float32))


def test_mirror_batch_by_hand():
    b = _batch()
    mask = np.array([True, False, True, False])
    m = mirror_batch(b, mask)
    for i in range(4):
        if mask[i]:
            assert np.array_equal(m.obs_image[i], b.obs_image[i][:, :, ::-1])  # width flipped, rows kept
            assert np.array_equal(m.next_image[i], b.next_image[i][:, :, ::-1])
            assert m.obs_goal[i].tolist() == [b.obs_goal[i, 0], -b.obs_goal[i, 1]]
            assert m.next_goal[i].tolist() == [b.next_goal[i, 0], -b.next_goal[i, 1]]
            assert m.action[i].tolist() == [b.action[i, 0], 4 - b.action[i, 1]]
            assert m.teacher[i].tolist() == [b.teacher[i, 0], 4 - b.teacher[i, 1]]
            assert m.teacher_velocity[i].tolist() == [b.teacher_velocity[i, 0], -b.teacher_velocity[i, 1]]
        else:
            for name in ("obs_image", "next_image", "obs_goal", "next_goal", "action", "teacher", "teacher_velocity"):
                assert np.array_equal(getattr(m, name)[i], getattr(b, name)[i]), name
    assert np.array_equal(m.reward, b.reward) and np.array_equal(m.terminated, b.terminated)
    # the input batch is left as it was, and mirroring twice gives it back
    assert np.array_equal(_batch().obs_image, b.obs_image)
    twice = mirror_batch(m, mask)
    for name in ("obs_image", "next_image", "obs_goal", "next_goal", "action", "teacher", "teacher_velocity"):
        assert np.array_equal(getattr(twice, name), getattr(b, name)), name


def test_mirror_batch_negates_every_stacked_bearing():
    b = _batch()
    b.obs_goal = np.arange(16, dtype=np.float32).reshape(4, 4)  # (distance, bearing) at two stacked times
    b.next_goal = b.obs_goal + 100
    m = mirror_batch(b, np.array([False, True, False, False]))
    assert m.obs_goal[1].tolist() == [4, -5, 6, -7] and m.next_goal[1].tolist() == [104, -105, 106, -107]
    assert m.obs_goal[0].tolist() == [0, 1, 2, 3]


def test_mirror_batch_without_next_states():
    """Imitation alone samples no s' (empty arrays): those are left alone."""
    b = _batch()
    b.next_image = b.next_image[:0]
    b.next_goal = b.next_goal[:0]
    m = mirror_batch(b, np.ones(4, bool))
    assert m.next_image.shape[0] == 0 and np.array_equal(m.obs_image, b.obs_image[..., ::-1])


@pytest.mark.parametrize("goal_dim", [2, 4])
def test_mirrored_q_is_equivariant_and_the_mean_of_both_views(goal_dim):
    torch.manual_seed(0)
    net = QNetwork(NetworkConfig(image_size=48, frame_stack=2, goal_dim=goal_dim)).eval()
    both = MirroredQ(net).eval()
    image = torch.randint(0, 256, (3, 6, 48, 48), dtype=torch.uint8)
    goal = torch.randn(3, goal_dim)
    flip_goal = goal * torch.tensor([1.0, -1.0] * (goal_dim // 2))
    with torch.no_grad():
        q = both(image, goal)
        qm = both(torch.flip(image, dims=[-1]), flip_goal)
        direct, mirrored = net(image, goal), net(torch.flip(image, dims=[-1]), flip_goal)
    # by hand: forward heads averaged as they are, lateral levels reversed before averaging
    assert torch.allclose(q[0], (direct[0] + mirrored[0]) / 2, atol=1e-6)
    assert torch.allclose(q[LATERAL], (direct[1] + torch.flip(mirrored[1], dims=[-1])) / 2, atol=1e-6)
    # the mirrored scene gets the mirrored answer exactly: forward the same, lateral reversed
    assert torch.allclose(qm[0], q[0], atol=1e-5)
    assert torch.allclose(qm[LATERAL], torch.flip(q[LATERAL], dims=[-1]), atol=1e-5)
    # and a plain network is not equivariant by itself (so the check above can fail)
    assert not torch.allclose(mirrored[0], direct[0], atol=1e-3)
