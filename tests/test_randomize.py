"""The randomised world (sim/randomize.py) and its use by the environment."""

import dataclasses

import numpy as np
import pytest

from sim.envs import TelloNPEEnv
from sim.randomize import NOMINAL, STRESS, TRAINING, Conditions, Randomization, apply_picture, palette_colors
from tello_npe.arena import parse_arena
from tello_npe.camera import CameraParams

OPEN = parse_arena({
    "name": "open", "bounds": {"min": [-10, -5, 0], "max": [10, 5, 4]},
    "start": {"position": [-8, 0]}, "goals": {"g": {"position": [8, 0, 0.5], "radius": 1.0}},
    "obstacles": [{"shape": "box", "position": [0, 0], "size": [1, 1, 2], "color": [0.8, 0.1, 0.1]}],
}, "open")


def _frame(seed=0):
    return np.random.default_rng(seed).integers(40, 200, (24, 24, 3), dtype=np.uint8)


def test_nominal_picture_is_the_rendered_frame():
    f = _frame()
    assert apply_picture(f, Conditions(), np.random.default_rng(0)) is f


def test_picture_exposure_white_balance_and_noise():
    f = _frame()
    rng = np.random.default_rng(0)
    bright = apply_picture(f, Conditions(brightness=1.2), rng)
    np.testing.assert_allclose(bright.astype(float), np.clip(f * 1.2, 0, 255), atol=1.0)
    red = apply_picture(f, Conditions(color_gain=(1.1, 1.0, 0.9)), rng)
    assert red[..., 0].mean() > f[..., 0].mean() and red[..., 2].mean() < f[..., 2].mean()
    flat = apply_picture(f, Conditions(contrast=0.5), rng)
    assert flat.std() < 0.6 * f.std()
    a = apply_picture(f, Conditions(noise_std=5.0), rng)
    b = apply_picture(f, Conditions(noise_std=5.0), rng)
    assert not np.array_equal(a, b)  # per frame
    assert 3.0 < float(np.std(a.astype(float) - f)) < 7.0
    jpeg = apply_picture(f, Conditions(jpeg_quality=30), rng)
    assert jpeg.shape == f.shape and jpeg.dtype == np.uint8 and not np.array_equal(jpeg, f)


def test_draws_stay_in_their_ranges_and_are_seeded():
    draws = [TRAINING.draw(np.random.default_rng(s)) for s in range(200)]
    fov = [c.diagonal_fov_deg for c in draws]
    pitch = [c.pitch_deg for c in draws]
    assert TRAINING.diagonal_fov_deg[0] <= min(fov) and max(fov) <= TRAINING.diagonal_fov_deg[1]
    assert TRAINING.pitch_deg[0] <= min(pitch) and max(pitch) <= TRAINING.pitch_deg[1]
    assert max(pitch) - min(pitch) > 20  # it really varies
    assert {c.palette for c in draws} == {"jitter", "muted"}  # vivid colours are never trained on
    assert all(0.0 <= c.latency_s <= 0.3 for c in draws)
    assert 30 < sum(c == Conditions(palette="jitter") for c in draws) < 70  # a quarter nominal
    assert TRAINING.draw(np.random.default_rng(5)) == TRAINING.draw(np.random.default_rng(5))
    assert "vivid" in STRESS.palette


def test_card_round_trip_and_unknown_keys():
    assert Randomization.from_dict(TRAINING.to_dict()) == TRAINING
    with pytest.raises(ValueError, match="unknown key 'fov'"):
        Randomization.from_dict({"fov": [60, 80]})
    cell = TRAINING.fixed(pitch_deg=-15.0, palette="vivid")
    assert cell.pitch_deg == (-15.0, -15.0) and cell.palette == ("vivid",)


def test_vivid_and_muted_palettes_differ_in_saturation():
    import colorsys

    def sat(mode):
        c = Conditions(palette=mode, palette_seed=3)
        _, _, obstacles = palette_colors(c, (0.5, 0.5, 0.5), (0.8, 0.8, 0.8), [(1, 1, 1)] * 50)
        return [colorsys.rgb_to_hsv(*o)[1] for o in obstacles]

    assert max(sat("muted")) <= 0.55 + 1e-9 and min(sat("vivid")) >= 0.75 - 1e-9
    arena = palette_colors(Conditions(), (0.1, 0.2, 0.3), (0.4, 0.5, 0.6), [(0.7, 0.8, 0.9)])
    assert arena == ((0.1, 0.2, 0.3), (0.4, 0.5, 0.6), [(0.7, 0.8, 0.9)])


def test_environment_is_reproducible_under_randomisation():
    env = TelloNPEEnv(OPEN, image_size=24, frame_stack=2, randomization=TRAINING)
    a, _ = env.reset(seed=11)
    ca = env.conditions
    b, _ = env.reset(seed=12)
    assert env.conditions != ca
    c, _ = env.reset(seed=11)
    assert env.conditions == ca and np.array_equal(a["image"], c["image"])
    assert env.twin.camera.diagonal_fov_deg == pytest.approx(ca.diagonal_fov_deg)
    assert env.twin.camera.pitch_deg == pytest.approx(ca.pitch_deg)
    env.close()


def test_nominal_world_keeps_the_given_camera():
    cam = CameraParams(diagonal_fov_deg=60.0, pitch_deg=-11.0)
    env = TelloNPEEnv(OPEN, image_size=24, frame_stack=1, camera=cam, randomize_appearance=False)
    env.reset(seed=0)
    assert env.twin.camera == cam and env.randomization == NOMINAL
    env.close()


def test_a_one_camera_world_draws_around_that_camera_and_flies_its_nominal_episodes_with_it():
    world = TRAINING.around_camera(66.0, -11.0, 4.0)
    assert world.diagonal_fov_deg == (62.0, 70.0) and world.pitch_deg == (-15.0, -7.0)
    assert world.brightness == TRAINING.brightness and world.nominal_probability == TRAINING.nominal_probability
    draws = [world.draw(np.random.default_rng(s)) for s in range(200)]
    nominal = [c for c in draws if c.palette == "jitter" and c.brightness == 1.0]
    assert 30 < len(nominal) < 70  # the nominal quarter, now with this camera and not the twin's
    assert all((c.diagonal_fov_deg, c.pitch_deg) == (66.0, -11.0) for c in nominal)
    assert all(62.0 <= c.diagonal_fov_deg <= 70.0 and -15.0 <= c.pitch_deg <= -7.0 for c in draws)
    assert Randomization.from_dict(world.to_dict()) == world  # what the card records reads back
    assert TRAINING.draw(np.random.default_rng(0)).diagonal_fov_deg != 66.0


def test_training_with_a_camera_margin_renders_around_the_file(tmp_path):
    from tello_npe.learn.train import Settings, make_env

    toml = tmp_path / "camera.toml"
    toml.write_text("[camera]\ndiagonal_fov_deg = 64.0\npitch_deg = -9.0\n")
    s = dataclasses.replace(Settings(), camera=str(toml), camera_margin_deg=3.0, image_size=24, surprise=0)
    env = make_env("simple", s)
    seen = set()
    for seed in range(12):
        env.reset(seed=seed)
        cam = env.twin.camera
        assert 61.0 <= cam.diagonal_fov_deg <= 67.0 and -12.0 <= cam.pitch_deg <= -6.0
        seen.add(round(cam.diagonal_fov_deg, 3))
    assert len(seen) > 3  # drawn, not fixed
    assert env.randomization.nominal_camera == (64.0, -9.0)
    env.close()


def test_any_camera_is_seen_through_the_canonical_one():
    """Another lens or tilt is re-projected into the canonical camera: the box stands where the canonical camera
    shows it, and what the lens does not cover is black (a pitched-down camera misses the top, a narrow one the
    rim)."""
    def picture(**cam):
        env = TelloNPEEnv(OPEN, image_size=48, frame_stack=1, camera=CameraParams(**cam), randomize_appearance=False)
        obs, _ = env.reset(seed=0)
        raw = env.twin.render(48, 48)
        env.close()
        return obs["image"].transpose(1, 2, 0), raw

    level, level_raw = picture()
    red = lambda img: (img[..., 0] > 100) & (img[..., 1] < 60)  # noqa: E731 - the red box
    for cam in ({"pitch_deg": -15.0}, {"diagonal_fov_deg": 60.0}, {"diagonal_fov_deg": 88.0, "pitch_deg": 5.0}):
        seen, raw = picture(**cam)
        assert not np.array_equal(raw, level_raw)  # the lens itself sees differently
        ys, xs = np.nonzero(red(seen))
        y0, x0 = np.nonzero(red(level))
        assert len(ys) == pytest.approx(len(y0), rel=0.3), cam  # as large as the canonical camera has it
        assert abs(xs.mean() - x0.mean()) < 1.0 and abs(ys.mean() - y0.mean()) < 1.0, cam  # and where
    down, _ = picture(pitch_deg=-15.0)
    assert down[:6].max() == 0 and down[-6:].max() > 0  # the top is not covered, the bottom is
    narrow, _ = picture(diagonal_fov_deg=60.0)
    assert narrow[:, :4].max() == 0 and narrow[:, -4:].max() == 0 and narrow[24, 24].max() > 0


def test_latency_shows_a_frame_from_before_the_step():
    """With the latency equal to the step, a step's frame is the picture at its start."""
    lag = Randomization(latency_s=(0.3, 0.3))
    env = TelloNPEEnv(OPEN, image_size=32, frame_stack=1, randomization=lag, randomize_appearance=False)
    obs0, _ = env.reset(seed=0)
    obs1, *_ = env.step(np.array([4, 2]))  # full speed ahead
    assert np.array_equal(obs0["image"], obs1["image"])
    obs2, *_ = env.step(np.array([4, 2]))
    assert not np.array_equal(obs1["image"], obs2["image"])
    env.close()


def test_rc_scale_changes_how_far_a_command_goes():
    def distance(scale):
        env = TelloNPEEnv(OPEN, image_size=16, frame_stack=1, randomization=Randomization(rc_scale=(scale, scale)))
        env.reset(seed=0)
        x0 = env.twin.position[0]
        for _ in range(5):
            env.step(np.array([3, 2]))  # half speed ahead
        d = env.twin.position[0] - x0
        env.close()
        return d

    assert distance(0.5) == pytest.approx(0.5 * distance(1.0), rel=0.02)


def test_random_light_and_palette_reach_the_render():
    env = TelloNPEEnv(OPEN, image_size=32, frame_stack=1, randomize_appearance=False,
                      randomization=dataclasses.replace(NOMINAL, palette=("vivid",), light=True))
    a, _ = env.reset(seed=0)
    b, _ = env.reset(seed=1)
    assert not np.array_equal(a["image"], b["image"])
    env.close()


def test_the_arena_palette_renders_the_flight_rigs_colours():
    # The env's twin jitters colours per layout; palette "arena" paints the file's own back, so that the frame is
    # the one a twin without that jitter (the flight rig's, sim/rig.py) renders at the same pose.
    from sim.twin import Twin

    exact = TelloNPEEnv("lab", image_size=32, frame_stack=1, reproject=False,
                        randomization=NOMINAL.fixed(palette="arena"))
    jittered = TelloNPEEnv("lab", image_size=32, frame_stack=1, reproject=False)
    seen, _ = exact.reset(seed=3)
    other, _ = jittered.reset(seed=3)
    rig = Twin(exact.arena)
    rig.reset(layout=exact.twin.layout, flying=True, altitude=exact.altitude)
    frame = rig.render(32, 32)
    rig.close()
    exact.close()
    jittered.close()
    assert np.array_equal(seen["image"][:3].transpose(1, 2, 0), frame)
    assert not np.array_equal(other["image"], seen["image"])
