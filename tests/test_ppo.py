"""The search-and-rescue seed's PPO baseline: its rewards, its observations, a tiny run, the settings' checks."""

import argparse
import csv
import dataclasses
import json
import math

import numpy as np
import pytest

from sim.ppo_env import (ODOMETRY, HeuristicReward, PPOEnv, Transition, heuristic_reward, laser_observation_space,
                         odometry, reward_function, risk_seeker_reward, simple_reward)
from tello_npe.arena import Cylinder, Layout, load_arena
from tello_npe.learn import train as train_mod
from tello_npe.learn.train import Settings


# -- rewards, by hand ---------------------------------------------------------------------------


def test_simple_reward():
    assert simple_reward(Transition("success", 87, 0.9)) == 1.0
    assert simple_reward(Transition("collision", 5, 10.0)) == -1.0
    assert simple_reward(Transition("out_of_bounds", 5, 10.0)) == -1.0  # a wall is an obstacle
    assert simple_reward(Transition("timeout", 200, 3.0)) == 0.0
    assert simple_reward(Transition(None, 3, 3.0, margin=0.01)) == 0.0


def test_risk_seeker_reward():
    assert risk_seeker_reward(Transition("success", 87, 0.9)) == 1.0
    assert risk_seeker_reward(Transition("collision", 5, 10.0)) == pytest.approx(-0.1)
    assert risk_seeker_reward(Transition("out_of_bounds", 5, 10.0)) == pytest.approx(-0.1)
    assert risk_seeker_reward(Transition("timeout", 200, 3.0)) == 0.0
    assert risk_seeker_reward(Transition(None, 3, 3.0)) == 0.0


def test_heuristic_reward_by_hand():
    h = heuristic_reward
    assert h(Transition("success", 87, 0.9)) == pytest.approx(1000 - 87)
    assert h(Transition("collision", 5, 10.0, margin=-0.1)) == -10000.0
    assert h(Transition("out_of_bounds", 5, 10.0)) == -10000.0
    # far from everything: the instant term alone, -1 per metre
    assert h(Transition(None, 3, 5.0)) == pytest.approx(-5.0)
    assert h(Transition("timeout", 200, 5.0)) == pytest.approx(-5.0)  # a timeout is no terminal reward
    # within 2 m of the goal: + 10 (1 - d / 2)
    assert h(Transition(None, 3, 1.5)) == pytest.approx(-1.5 + 10 * 0.25)
    assert h(Transition(None, 3, 2.0)) == pytest.approx(-2.0)  # the attraction starts at 0
    # within 0.5 m of a collision: - (1 / m - 1 / 0.5)
    assert h(Transition(None, 3, 5.0, margin=0.25)) == pytest.approx(-5.0 - (4.0 - 2.0))
    assert h(Transition(None, 3, 5.0, margin=0.5)) == pytest.approx(-5.0)
    assert h(Transition(None, 3, 5.0, margin=0.01)) == pytest.approx(-5.0 - (20.0 - 2.0))  # m clipped at 0.05
    # both at once
    assert h(Transition(None, 3, 1.0, margin=0.2)) == pytest.approx(-1.0 + 5.0 - (5.0 - 2.0))
    # other constants
    mine = HeuristicReward(distance_gain=0.1, attraction_gain=0.0, repulsion_gain=0.0)
    assert heuristic_reward(Transition(None, 3, 1.0, margin=0.2), mine) == pytest.approx(-0.1)
    assert reward_function("heuristic")(Transition("success", 10, 0.5)) == 990.0
    assert reward_function("simple") is simple_reward and reward_function("risk-seeker") is risk_seeker_reward
    with pytest.raises(ValueError, match="none of simple, risk-seeker, heuristic"):
        reward_function("greedy")


def test_odometry_by_hand():
    o = odometry((15.0, -7.5, 1.0), math.pi / 2, (0.5, -0.25, 0.0), math.pi / 2, (-15, -7.5, 0), (15, 7.5, 5), 1.0)
    np.testing.assert_allclose(o, [1.0, -1.0, 0.0, 1.0, 0.5, -0.25, 0.5], atol=1e-7)
    assert len(o) == len(ODOMETRY) and o.dtype == np.float32
    np.testing.assert_allclose(odometry((0, 0, 1), 0.0, (2.0, 0.0, 0), 0.0, (-15, -7.5, 0), (15, 7.5, 5), 2.0)[:5],
                               [0, 0, 1, 0, 1.0])


# -- the environment ----------------------------------------------------------------------------


def _base(arena="simple", **kw):
    from sim.envs import TelloNPEEnv

    return TelloNPEEnv(arena=arena, image_size=kw.pop("image_size", 16), frame_stack=kw.pop("frame_stack", 2), **kw)


def test_laser_observation_shape_and_scan():
    env = PPOEnv(_base(), observation="laser", reward="simple")
    obs, info = env.reset(seed=3)
    rays = env.laser.rays
    assert obs.shape == (rays + len(ODOMETRY) + 2,) and obs.dtype == np.float32
    assert env.observation_space == laser_observation_space(rays) and env.observation_space.contains(obs)
    # the scan is the laser's from the twin's pose, in units of the range; the goal the camera policy's features
    tw = env.env.twin
    from sim.laser import laser_scan

    a = env.env.arena
    expected = laser_scan(tw.position[0], tw.position[1], tw.yaw, tw.layout.obstacles, a.bounds_min, a.bounds_max,
                          rays, 360.0, env.laser.max_range, z=tw.position[2]) / env.laser.max_range
    np.testing.assert_allclose(obs[:rays], expected, rtol=1e-6)
    np.testing.assert_allclose(obs[-2:], env.env._goal_features())
    # the start of simple: at (-13, 0) in a 30 x 15 hall, heading +x, at rest
    np.testing.assert_allclose(obs[rays:rays + 2], [-13 / 15, 0.0], atol=0.03)
    np.testing.assert_allclose(obs[rays + 2:rays + 4], [1.0, 0.0], atol=1e-6)
    # no frame was rendered: the laser reads nothing of the camera
    assert env.env.render_frames is False and not env.env.render().any()
    obs, r, *_ = env.step(np.array([4, 2]))
    assert obs[rays + 4] > 0.1  # moving forward
    env.close()


def test_camera_observation_is_the_twin_environments():
    env = PPOEnv(_base(image_size=32, frame_stack=3), observation="camera", reward="risk-seeker")
    obs, _ = env.reset(seed=3)
    assert set(obs) == {"image", "goal"} and obs["image"].shape == (9, 32, 32) and obs["goal"].shape == (2,)
    assert env.observation_space == env.env.observation_space and env.observation_space.contains(obs)
    assert obs["image"].any()  # rendered
    env.close()


def test_render_frames_changes_nothing_but_the_picture():
    """TelloNPEEnv(render_frames=False): black frames, the same flight (the default renders)."""
    a, b = _base(), _base(render_frames=False)
    assert a.render_frames is True
    oa, _ = a.reset(seed=11)
    ob, _ = b.reset(seed=11)
    assert oa["image"].any() and not ob["image"].any()
    for k in range(15):
        action = np.array([4, k % 5])
        ra = a.step(action)
        rb = b.step(action)
        np.testing.assert_array_equal(a.twin.position, b.twin.position)
        assert ra[1] == rb[1] and ra[4]["outcome"] == rb[4]["outcome"]
        np.testing.assert_array_equal(ra[0]["goal"], rb[0]["goal"])
    a.close()
    b.close()


def _fly_forward(env, layout):
    obs, info = env.reset(seed=0, options={"layout": layout})
    rewards, infos = [], []
    while True:
        obs, r, terminated, truncated, info = env.step(np.array([4, 2]))  # full speed ahead
        rewards.append(r)
        infos.append(info)
        if terminated or truncated:
            return rewards, infos


def test_the_rewards_in_the_environment():
    arena = load_arena("simple")
    goal = arena.goal()
    blocked = Layout((Cylinder(-10.0, 0.0, 0.5, 2.0),), (-13.0, 0.0), 0.0, goal)
    free = Layout((), (-13.0, 0.0), 0.0, goal)
    for name, hit in (("simple", -1.0), ("risk-seeker", -0.1), ("heuristic", -10000.0)):
        env = PPOEnv(_base(max_steps=150), observation="laser", reward=name)
        rewards, infos = _fly_forward(env, blocked)
        assert infos[-1]["outcome"] == "collision" and rewards[-1] == pytest.approx(hit)
        assert infos[-1]["episode"]["r"] == pytest.approx(sum(rewards)) and infos[-1]["is_success"] is False
        margins = [i["margin"] for i in infos]
        assert margins[-1] < 0.0 < margins[0] and margins == sorted(margins, reverse=True)  # closing in
        if name != "heuristic":
            assert rewards[:-1] == [0.0] * (len(rewards) - 1)
        else:  # the dense term: -d, then the repulsion as the cylinder comes near
            for r, i in zip(rewards[:-1], infos[:-1]):
                assert r == pytest.approx(heuristic_reward(Transition(None, i["steps"], i["distance"], i["margin"])))
            assert rewards[-2] < -infos[-2]["distance"]
        rewards, infos = _fly_forward(env, free)
        assert infos[-1]["outcome"] == "success" and infos[-1]["is_success"] is True
        n = infos[-1]["steps"]
        assert rewards[-1] == pytest.approx({"simple": 1.0, "risk-seeker": 1.0, "heuristic": 1000.0 - n}[name])
        env.close()


def test_arenas_in_turn_and_the_training_layout_seeds():
    env = PPOEnv([_base("simple"), _base("lab")], observation="laser", layout_seed=lambda e: 100 + e)
    names = []
    for _ in range(3):
        _, info = env.reset(seed=999)  # the training's seeds, whatever SB3 passes
        names.append((info["arena"], info["layout_seed"]))
    assert names == [("simple", 100), ("lab", 101), ("simple", 102)]
    layout = env.envs[0].twin.layout
    direct = _base("simple")
    direct.reset(seed=102)
    assert direct.twin.layout == layout
    direct.close()
    env.close()
    with pytest.raises(ValueError, match="observation 'sonar'"):
        PPOEnv(_base(), observation="sonar")


# -- settings -----------------------------------------------------------------------------------


def _parse(argv):
    parser = argparse.ArgumentParser()
    train_mod.add_arguments(parser)
    return train_mod.settings_from_args(parser.parse_args(["--out", "x"] + argv))


def test_the_ppo_recipe_and_method_ppo_over_another_recipe():
    from tello_npe.tomlfile import tomllib

    s, record = train_mod.resolve_settings("ppo")
    assert record["path"] == "tello_npe/configs/train/ppo.toml"
    assert (s.method, s.observation, s.ppo_reward, s.init_from, s.teacher_act_start) == ("ppo", "laser", "simple", "",
                                                                                         0.0)
    assert (s.learning_rate, s.batch_size, s.max_grad_norm, s.ppo_rollout_steps) == (3e-4, 64, 0.5, 2048)
    text = train_mod.config_path("ppo").read_text()
    header = text.split("\n\n")[0]
    assert header.startswith("# ppo:") and "Method: ppo" in header and "Reproduces" in header
    for line in text.splitlines():  # every key that differs from the default says so
        if "=" in line and not line.startswith("#"):
            key = line.split("=")[0].strip()
            if tomllib.loads(line.split("#")[0])[key] != getattr(Settings(), key):
                assert "#" in line, key
    # --method ppo over the shipped recipe: SB3's PPO, random weights, no teacher acting
    p = _parse(["--method", "ppo", "--observation", "laser", "--ppo-reward", "heuristic"])
    assert (p.init_from, p.teacher_act_start, p.teacher_act_end, p.learning_rate, p.hidden) == ("", 0.0, 0.0, 3e-4,
                                                                                                "64,64")
    assert _parse(["--method", "ppo", "--learning-rate", "1e-3"]).learning_rate == 1e-3  # flags still win
    # the other methods: the PPO settings at their defaults, and older records read as that
    assert Settings().observation == "camera" and Settings().ppo_reward == "simple"
    old = {k: v for k, v in dataclasses.asdict(Settings()).items() if k not in train_mod.PPO_KEYS}
    assert train_mod.from_record(old, "old run.json") == Settings()


@pytest.mark.parametrize("argv, message", [
    (["--observation", "laser"], "--observation: observation 'laser' is method ppo's, but the method is imitation"),
    (["--ppo-reward", "heuristic"], "--ppo-reward: ppo_reward 'heuristic' is method ppo's, but the method is"),
    (["--config", "d3qn", "--laser-rays", "8"], "--laser-rays: laser_rays 8 is method ppo's, but the method is d3qn"),
    (["--config", "ppo", "--observation", "camera", "--laser-rays", "8"],
     "--laser-rays: laser_rays 8 is the laser's, but the observation is camera"),
    (["--config", "ppo", "--init-from", "models/npe.onnx"], "--init-from: init_from 'models/npe.onnx' is an exported "
                                                            "Q-network, which cannot start a PPO policy"),
    (["--config", "ppo", "--teacher-act-start", "0.5"], "--teacher-act-start: method ppo is on-policy and has no "
                                                        "teacher, but the teacher would act"),
    (["--config", "ppo", "--batch-size", "4096"], "--batch-size: method ppo: a minibatch of 4096 is more than a "
                                                  "rollout of 2048 steps"),
    (["--config", "ppo", "--bf16"], "--bf16: method ppo runs in float32"),
    (["--config", "ppo", "--laser-fov-deg", "400"], "--laser-fov-deg: laser_fov_deg must lie in (0, 360], got 400"),
    (["--config", "ppo", "--laser-fov-deg", "0"], "--laser-fov-deg must be > 0, got 0.0"),
    (["--config", "ppo", "--ppo-rollout-steps", "1"], "--ppo-rollout-steps must be >= 2, got 1"),
    (["--config", "ppo", "--ppo-gae-lambda", "1.5"], "--ppo-gae-lambda must lie in [0, 1], got 1.5"),
])
def test_nonsense_is_refused_in_one_line(tmp_path, capsys, argv, message):
    from tello_npe import cli

    assert cli.main(["train", "--out", str(tmp_path / "run")] + argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1 and message in err, err
    assert not (tmp_path / "run").exists()


def test_a_recipe_with_an_unknown_reward_is_refused(tmp_path, capsys):
    from tello_npe import cli

    recipe = tmp_path / "bad.toml"
    recipe.write_text('method = "ppo"\nppo_reward = "greedy"\ninit_from = ""\nteacher_act_start = 0.0\n')
    assert cli.main(["train", "--out", str(tmp_path / "run"), "--config", str(recipe)]) == 2
    err = capsys.readouterr().err
    assert "key 'ppo_reward' must be one of simple, risk-seeker, heuristic, got 'greedy'" in err


# -- a tiny run ---------------------------------------------------------------------------------

TINY = ["--arena", "simple", "--max-steps", "40", "--ppo-rollout-steps", "64", "--batch-size", "32",
        "--ppo-epochs", "2", "--eval-episodes", "1", "--quiet", "--seed", "1"]


def _run(tmp_path, name, extra):
    out = tmp_path / name
    parser = argparse.ArgumentParser()
    train_mod.add_arguments(parser)
    assert train_mod.run(parser.parse_args(["--config", "ppo", "--out", str(out)] + TINY + extra)) == 0
    return out


def _check_run(out, observation, episodes):
    from tello_npe.learn.ppo import CSV_FIELDS, DIAGNOSTICS

    record = json.loads((out / "run.json").read_text())
    assert record["method"] == "ppo" and record["status"] == "finished" and record["seed"] == 1
    assert record["settings"]["observation"] == observation and record["command"]
    assert record["config"]["name"] == "ppo"
    progress = record["progress"]
    assert progress["episodes"] >= episodes and progress["env_steps"] > 0 and progress["wall_seconds"] > 0
    assert progress["iterations"] >= 1 and progress["updates"] >= 2
    assert record["env"]["observation"] == observation
    ev = record["evaluation"]["simple"]
    assert ev["episodes"] == 1 and ev["success_rate"] + ev["collision_rate"] + ev["timeout_rate"] == pytest.approx(1)
    with open(out / "ppo.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows and list(rows[0]) == CSV_FIELDS
    for row in rows:
        for key in DIAGNOSTICS:
            assert math.isfinite(float(row[key])), (key, row)
    assert any(row["success_rate"] != "" for row in rows)
    assert [int(r["env_steps"]) for r in rows] == [64 * (i + 1) for i in range(len(rows))]
    assert (out / "ppo.png").stat().st_size > 5000 and (out / "policy.zip").exists()
    return record


@pytest.mark.slow
def test_a_tiny_laser_run_writes_its_diagnostics_and_evaluates(tmp_path, capsys):
    out = _run(tmp_path, "laser", ["--episodes", "8", "--ppo-reward", "heuristic", "--laser-rays", "16",
                                   "--eval-every", "4"])
    record = _check_run(out, "laser", 8)
    assert record["env"]["observation_shape"] == [16 + 7 + 2] and record["env"]["laser"]["rays"] == 16
    assert (out / "best.zip").exists()
    from tello_npe.learn import ppo

    assert ppo.main([str(out), "--episodes", "2", "--max-steps", "20", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["simple"]["episodes"] == 2 and got["simple"]["max_steps"] == 20
    # the evaluation flies tello-npe eval's layouts
    from tello_npe.learn.episodes import eval_seeds

    s, model = ppo.load_run(out)
    env = ppo.make_ppo_env(s, ["simple"], max_steps=20, randomization="nominal")
    results = ppo.run_ppo_episodes(model, env, eval_seeds(0, 2))
    env.close()
    assert [r["seed"] for r in results] == eval_seeds(0, 2)
    # a PPO run does not resume
    parser = argparse.ArgumentParser()
    train_mod.add_arguments(parser)
    assert train_mod.run(parser.parse_args(["--out", str(out), "--resume"])) == 2
    assert "a PPO run does not resume" in capsys.readouterr().err


@pytest.mark.slow
def test_a_tiny_camera_run(tmp_path):
    out = _run(tmp_path, "camera", ["--episodes", "5", "--ppo-reward", "heuristic", "--observation", "camera",
                                    "--image-size", "32", "--frame-stack", "2", "--conv-channels", "8,16",
                                    "--hidden", "32", "--goal-hidden", "8", "--eval-every", "0"])
    record = _check_run(out, "camera", 5)
    assert record["env"]["observation_shape"] == {"goal": [2], "image": [6, 32, 32]}
    assert not (out / "best.zip").exists()
