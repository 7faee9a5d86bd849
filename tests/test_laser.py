"""sim/laser.py: the simulated 2-D range scan against hand-computed geometry and the scalar reference."""

import math

import numpy as np
import pytest

from sim.laser import LaserParams, laser_scan, pack_obstacles, rays_per_ms, scan_angles, scan_with
from tello_npe.arena import Box, Cylinder
from tello_npe.geometry import ray_distances

LO, HI = np.array([-5.0, -5.0, 0.0]), np.array([5.0, 5.0, 3.0])


def test_scan_angles_right_to_left():
    np.testing.assert_allclose(scan_angles(4), [-math.pi, -math.pi / 2, 0.0, math.pi / 2])
    np.testing.assert_allclose(scan_angles(3, 90.0), [-math.pi / 4, 0.0, math.pi / 4])
    np.testing.assert_allclose(scan_angles(1, 60.0), [0.0])
    assert len(set(np.round(np.mod(scan_angles(360), 2 * math.pi), 9))) == 360  # no ray twice round the circle
    with pytest.raises(ValueError):
        scan_angles(0)


def test_the_walls_of_an_empty_room():
    # 4 rays: back, right, forward, left
    np.testing.assert_allclose(laser_scan(0.0, 0.0, 0.0, [], LO, HI, rays=4, max_range=10.0), [5, 5, 5, 5])
    np.testing.assert_allclose(laser_scan(2.0, 1.0, 0.0, [], LO, HI, rays=4, max_range=10.0), [7, 6, 3, 4])
    np.testing.assert_allclose(laser_scan(2.0, 1.0, 0.0, [], LO, HI, rays=4, max_range=5.0), [5, 5, 3, 4])
    # turned left by 90 deg: forward is +y
    np.testing.assert_allclose(laser_scan(2.0, 1.0, math.pi / 2, [], LO, HI, rays=4, max_range=10.0), [6, 3, 4, 7],
                               atol=1e-12)
    # a diagonal ray from the centre to a corner
    d = laser_scan(0.0, 0.0, 0.0, [], LO, HI, angles=[math.pi / 4], max_range=10.0)
    assert d[0] == pytest.approx(5 * math.sqrt(2))
    # outside the bounds every ray reads 0
    assert np.all(laser_scan(6.0, 0.0, 0.0, [], LO, HI, rays=8, max_range=10.0) == 0.0)


def test_a_cylinder_by_hand():
    c = [Cylinder(3.0, 0.0, 0.5, 2.0)]
    assert laser_scan(0.0, 0.0, 0.0, c, LO, HI, angles=[0.0], max_range=10)[0] == pytest.approx(2.5)
    theta = 0.1  # off-axis: the near root of |t (cos, sin) - (3, 0)| = 0.5
    expected = 3 * math.cos(theta) - math.sqrt(0.25 - 9 * math.sin(theta) ** 2)
    assert laser_scan(0.0, 0.0, 0.0, c, LO, HI, angles=[theta], max_range=10)[0] == pytest.approx(expected)
    # tangent angle: asin(0.5 / 3); just outside it the ray misses and reads the wall (5 / cos)
    miss = math.asin(0.5 / 3) + 1e-3
    assert laser_scan(0.0, 0.0, 0.0, c, LO, HI, angles=[miss], max_range=10)[0] == pytest.approx(5 / math.cos(miss))
    # pointing away, from inside
    assert laser_scan(0.0, 0.0, math.pi, c, LO, HI, angles=[0.0], max_range=10)[0] == pytest.approx(5.0)
    assert laser_scan(3.2, 0.0, 1.0, c, LO, HI, rays=5, max_range=10).tolist() == [0.0] * 5


def test_boxes_turned_and_straight_by_hand():
    # a 1 x 1 box turned 45 deg at (2, 0): its near corner at x = 2 - sqrt(2)/2
    diamond = [Box(2.0, 0.0, (1.0, 1.0, 2.0), yaw=math.pi / 4)]
    assert laser_scan(0.0, 0.0, 0.0, diamond, LO, HI, angles=[0.0], max_range=10)[0] == pytest.approx(
        2 - math.sqrt(2) / 2)
    # along y = 0.2 the ray meets the lower-left face x + y = 2 - sqrt(2)/2 (in the diamond's frame) at x = c - 0.2
    c = 2 - math.sqrt(2) / 2
    assert laser_scan(0.0, 0.2, 0.0, diamond, LO, HI, angles=[0.0], max_range=10)[0] == pytest.approx(c + 0.2)
    # a flat 2 x 0.4 box at (0, 1.5): the left ray meets its face y = 1.3; yawed 90 deg it turns end-on
    flat = [Box(0.0, 1.5, (2.0, 0.4, 2.0))]
    assert laser_scan(0.0, 0.0, 0.0, flat, LO, HI, angles=[math.pi / 2], max_range=10)[0] == pytest.approx(1.3)
    assert laser_scan(0.0, 0.0, math.pi / 2, flat, LO, HI, angles=[0.0], max_range=10)[0] == pytest.approx(1.3)
    end_on = [Box(0.0, 1.5, (2.0, 0.4, 2.0), yaw=math.pi / 2)]  # now 0.4 wide in x, 2 long in y: face at y = 0.5
    assert laser_scan(0.0, 0.0, 0.0, end_on, LO, HI, angles=[math.pi / 2], max_range=10)[0] == pytest.approx(0.5)
    # a ray parallel to a face, beside it, misses
    assert laser_scan(0.0, 1.0, 0.0, flat, LO, HI, angles=[0.0], max_range=10)[0] == pytest.approx(5.0)
    # from inside a box every ray reads 0
    assert laser_scan(0.5, 1.5, 0.3, flat, LO, HI, rays=7, max_range=10).tolist() == [0.0] * 7


def test_the_nearest_of_several_and_the_max_range():
    obstacles = [Cylinder(3.0, 0.0, 0.5, 2.0), Box(1.5, 0.0, (0.2, 1.0, 2.0)), Cylinder(0.0, -2.0, 0.3, 2.0)]
    d = laser_scan(0.0, 0.0, 0.0, obstacles, LO, HI, rays=4, max_range=10)
    np.testing.assert_allclose(d, [5.0, 1.7, 1.4, 5.0])  # back wall, cylinder on the right, box ahead, left wall
    np.testing.assert_allclose(laser_scan(0.0, 0.0, 0.0, obstacles, LO, HI, rays=4, max_range=1.5),
                               [1.5, 1.5, 1.4, 1.5])


def test_low_obstacles_below_the_scan_plane_are_not_seen():
    low = [Cylinder(2.0, 0.0, 0.5, 0.5), Box(0.0, 2.0, (1.0, 1.0, 0.6))]
    seen = laser_scan(0.0, 0.0, 0.0, low, LO, HI, rays=4, max_range=10)
    np.testing.assert_allclose(seen, [5.0, 5.0, 1.5, 1.5])  # z None: everything
    np.testing.assert_allclose(laser_scan(0.0, 0.0, 0.0, low, LO, HI, rays=4, max_range=10, z=1.0), [5.0] * 4)
    np.testing.assert_allclose(laser_scan(0.0, 0.0, 0.0, low, LO, HI, rays=4, max_range=10, z=0.55),
                               [5.0, 5.0, 5.0, 1.5])


def test_same_as_the_scalar_reference_on_random_layouts():
    rng = np.random.default_rng(7)
    for _ in range(100):
        obstacles = [Cylinder(*rng.uniform(-4, 4, 2), rng.uniform(0.1, 0.8), 2.0) for _ in range(4)] + \
                    [Box(*rng.uniform(-4, 4, 2), (rng.uniform(0.1, 2), rng.uniform(0.1, 2), 2.0),
                         float(rng.uniform(-math.pi, math.pi))) for _ in range(4)]
        x, y = rng.uniform(-5, 5, 2)
        yaw = float(rng.uniform(-math.pi, math.pi))
        angles = scan_angles(64, float(rng.choice([360.0, 270.0, 90.0])))
        expected = ray_distances((x, y), yaw, angles, obstacles, LO, HI, 7.0)
        got = laser_scan(x, y, yaw, pack_obstacles(obstacles), LO, HI, max_range=7.0, angles=angles)
        np.testing.assert_allclose(got, expected, atol=1e-9)


def test_noise_and_dropout_are_seeded_and_leave_misses_at_max_range():
    c = [Cylinder(2.0, 0.0, 0.5, 2.0)]
    big = np.array([-50.0, -50.0]), np.array([50.0, 50.0])  # walls out of range: only the cylinder returns
    clean = laser_scan(0.0, 0.0, 0.0, c, *big, rays=360, max_range=5.0)
    returned = clean < 5.0
    assert 0 < returned.sum() < 360
    a = laser_scan(0.0, 0.0, 0.0, c, *big, rays=360, max_range=5.0, noise_std=0.05, rng=np.random.default_rng(1))
    b = laser_scan(0.0, 0.0, 0.0, c, *big, rays=360, max_range=5.0, noise_std=0.05, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(a, b)
    assert np.all(a[~returned] == 5.0) and np.all((a >= 0) & (a <= 5.0))
    err = a[returned] - clean[returned]
    assert 0.02 < err.std() < 0.1 and abs(err.mean()) < 0.03
    dropped = laser_scan(0.0, 0.0, 0.0, c, *big, rays=360, max_range=5.0, dropout=1.0, rng=np.random.default_rng(1))
    assert np.all(dropped == 5.0)
    with pytest.raises(ValueError, match="needs an rng"):
        laser_scan(0.0, 0.0, 0.0, c, *big, rays=8, noise_std=0.1)


def test_params_and_scan_with():
    p = LaserParams(rays=3, fov_deg=90.0, max_range=4.0)
    np.testing.assert_allclose(scan_with(p, 0.0, 0.0, 0.0, [], LO, HI), [4.0, 4.0, 4.0])
    for bad in (dict(rays=0), dict(fov_deg=0.0), dict(fov_deg=361.0), dict(max_range=0.0), dict(noise_std=-1.0),
                dict(dropout=2.0)):
        with pytest.raises(ValueError):
            LaserParams(**bad)


def test_throughput():
    # measured here: about 1,400 rays/ms for 360 rays among 20 obstacles (one core); a loose floor for a busy CPU
    assert rays_per_ms(360, repeat=50) > 100
