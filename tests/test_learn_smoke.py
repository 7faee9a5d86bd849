"""End to end in the twin: train a few hundred steps, export, reload through the runtime, evaluate, resume."""

import argparse
import dataclasses
import json

import numpy as np
import pytest
import torch

from tello_npe.learn import evaluate as evaluate_mod
from tello_npe.learn import export as export_mod
from tello_npe.learn import train as train_mod
from tello_npe.learn.episodes import EVAL_SEED_BASE, VALIDATION_SEED_BASE, eval_seeds, train_layout_seed
from tello_npe.policy.runtime import Policy

pytestmark = pytest.mark.slow

TINY = ["--image-size", "32", "--frame-stack", "2", "--conv-channels", "8,16", "--hidden", "64",
        "--goal-hidden", "16", "--max-steps", "60", "--learning-starts", "100", "--train-frequency", "2",
        "--batch-size", "16", "--buffer-size", "2000", "--eval-every", "3", "--eval-episodes", "1",
        "--checkpoint-every", "2", "--threads", "1", "--init-from", "", "--surprise", "0"]


def parse(argv):
    parser = argparse.ArgumentParser()
    train_mod.add_arguments(parser)
    return parser.parse_args(argv)


RECIPE = """# tiny: NPE-DRL with alpha from 0.1, so that the TD term trains too
method = "npe"
alpha_start = 0.1
alpha_increment = 0.05
alpha_interval = 100
alpha_cap = 0.5
randomization = "nominal"
"""


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """`tello-npe train --config FILE` with flags over it."""
    root = tmp_path_factory.mktemp("runs")
    (root / "tiny.toml").write_text(RECIPE)
    out = root / "smoke"
    args = parse(["--config", str(root / "tiny.toml"), "--arena", "simple", "--episodes", "5", "--seed", "3",
                  "--out", str(out), "--quiet"] + TINY)
    assert train_mod.run(args) == 0
    return out


def test_export_refuses_a_run_that_barely_trained(trained, tmp_path, capsys):
    parser = argparse.ArgumentParser()
    export_mod.add_arguments(parser)
    assert export_mod.run(parser.parse_args([str(trained), "--out", str(tmp_path / "p.onnx")])) == 2
    err = capsys.readouterr().err
    assert "updates (fewer than 1000)" in err and "--allow-untrained" in err and not (tmp_path / "p.onnx").exists()
    assert export_mod.run(parser.parse_args([str(trained), "--out", str(tmp_path / "p.onnx"),
                                             "--allow-untrained"])) == 0
    assert (tmp_path / "p.onnx").exists()


def test_training_leaves_a_complete_run(trained):
    record = json.loads((trained / "run.json").read_text())
    assert record["status"] == "finished" and record["method"] == "npe" and record["seed"] == 3
    # the recipe's name and path, the flags over it, and every resolved setting
    assert record["config"]["name"] == "tiny" and record["config"]["path"].endswith("tiny.toml")
    assert record["config"]["builtin"] is False and record["config"]["overrides"]["image_size"] == 32
    assert record["settings"]["alpha_cap"] == 0.5 and record["settings"]["image_size"] == 32
    assert record["settings"]["buffer_size"] == 2000 and record["settings"]["mirror_augment"] == 0.5  # shipped's
    assert record["settings"] == dataclasses.asdict(train_mod.from_record(record["settings"], "run.json"))
    assert record["progress"]["episodes"] == 5
    assert record["progress"]["grad_steps"] > 0  # a few hundred steps, updates every 2 after 100
    assert record["env"]["goal_features"]["distance_scale"] > 0
    rows = (trained / "curves.csv").read_text().splitlines()
    assert len(rows) == 1 + 5
    assert (trained / "curves.png").stat().st_size > 1000
    for name in ("checkpoint.pt", "policy.pt", "best.pt", "state.json"):
        assert (trained / name).exists(), name


def test_export_reload_matches_torch(trained, tmp_path):
    onnx_path, card_path = export_mod.export(trained, tmp_path / "smoke.onnx")
    _, net = export_mod.load_run(trained)
    policy = Policy(onnx_path)
    card = json.loads(card_path.read_text())
    assert card["training"]["seed"] == 3 and card["method"] == "npe" and card["training"]["config"]["name"] == "tiny"
    assert card["inputs"]["image"]["shape"] == [None, 6, 32, 32]
    # real observations from the environment, not only random tensors
    env = train_mod.make_env("simple", train_mod.Settings(image_size=32, frame_stack=2))
    obs, info = env.reset(seed=EVAL_SEED_BASE)
    for _ in range(5):
        with torch.no_grad():
            expected = net(torch.from_numpy(obs["image"][None]), torch.from_numpy(obs["goal"][None]))
        got = policy.q_values(obs["image"], obs["goal"])
        for e, g in zip(expected, got):
            np.testing.assert_allclose(g, e[0].numpy(), rtol=1e-4, atol=1e-5)
        obs, *_ = env.step(info["teacher_action"])
    env.close()


def test_evaluate_runs_the_exported_policy(trained, tmp_path):
    onnx_path, _ = export_mod.export(trained, tmp_path / "e.onnx")
    summary, results = evaluate_mod.evaluate(str(onnx_path), "simple", episodes=2, seed=0, max_steps=30)
    assert summary["episodes"] == 2 and len(results) == 2
    assert summary["success_rate"] + summary["collision_rate"] + summary["timeout_rate"] == pytest.approx(1.0)
    assert [r["seed"] for r in results] == eval_seeds(0, 2)


def test_resume_continues_the_run(trained):
    args = parse(["--out", str(trained), "--resume", "--episodes", "7", "--quiet"])
    assert train_mod.run(args) == 0
    record = json.loads((trained / "run.json").read_text())
    assert record["progress"]["episodes"] == 7 and record["settings"]["image_size"] == 32
    episodes = [int(line.split(",")[0]) for line in (trained / "curves.csv").read_text().splitlines()[1:]]
    assert episodes == list(range(1, 8))


def test_layout_seeds_are_disjoint():
    # training seeds < 50 with fewer than 100,000 episodes stay below validation, validation below eval
    assert train_layout_seed(49, 99_999) < VALIDATION_SEED_BASE
    assert VALIDATION_SEED_BASE + 10_000 < min(eval_seeds(0, 100)) == EVAL_SEED_BASE
    assert train_layout_seed(1, 5) != train_layout_seed(0, 5) and len(set(eval_seeds(3, 100))) == 100


def test_evaluate_takes_an_arena_file(trained, tmp_path):
    from tello_npe.arena import load_arena

    source = load_arena("simple").source
    arena_file = tmp_path / "my_arena.toml"
    arena_file.write_text(open(source).read())  # a copy outside the package: eval takes any arena file
    onnx_path, _ = export_mod.export(trained, tmp_path / "f.onnx")
    summary, _ = evaluate_mod.evaluate(str(onnx_path), str(arena_file), episodes=1, seed=0, max_steps=20)
    assert summary["episodes"] == 1
    apf, _ = evaluate_mod.evaluate(None, str(arena_file), episodes=1, seed=0, method="apf", max_steps=400)
    assert apf["success_rate"] == 1.0  # the teacher solves simple layouts


def test_the_teacher_alone_flies_at_the_max_speed_it_is_given():
    # eval --method apf --max-speed: the teacher's outer levels at that speed (a policy flies its card's)
    fast, _ = evaluate_mod.evaluate(None, "simple", episodes=1, seed=0, method="apf", max_steps=400)
    slow, episodes = evaluate_mod.evaluate(None, "simple", episodes=1, seed=0, method="apf", max_steps=400,
                                           max_speed=0.5)
    assert fast["success_rate"] == slow["success_rate"] == 1.0
    assert slow["mean_steps"] > 1.6 * fast["mean_steps"]
    step_seconds = 0.3
    assert episodes[0]["path_length"] / episodes[0]["steps"] <= 0.5 * step_seconds * 1.05


def test_ctrl_c_keeps_the_weights_and_says_so(tmp_path, monkeypatch):
    """A run stopped with Ctrl-C saves its checkpoint and final weights and records why it stopped."""
    calls = {"n": 0}
    update = train_mod.Learner.update

    def interrupted_update(self, batch, rng=None):
        calls["n"] += 1
        if calls["n"] == 30:
            raise KeyboardInterrupt
        return update(self, batch, rng)

    monkeypatch.setattr(train_mod.Learner, "update", interrupted_update)
    out = tmp_path / "stopped"
    args = parse(["--arena", "simple", "--episodes", "50", "--seed", "4", "--out", str(out),
                  "--quiet", "--frame-spacing", "2"] + TINY)
    assert train_mod.run(args) == 0
    record = json.loads((out / "run.json").read_text())
    assert record["status"] == "stopped (interrupted)" and record["progress"]["grad_steps"] == 29
    assert record["env"]["frame_interval"] == pytest.approx(0.6)
    assert (out / "policy.pt").exists() and (out / "checkpoint.pt").exists()


def test_a_run_of_the_previous_version_exports_and_resumes(trained, tmp_path):
    """A run of the version before recipes (method npe with alpha held at 0, the deleted settings at their
    do-nothing values, the depth head's size 0 in its network) exports as it is and resumes as method imitation."""
    import shutil

    old = tmp_path / "old"
    shutil.copytree(trained, old)
    record = json.loads((old / "run.json").read_text())
    record["settings"] = {**record["settings"], **train_mod.DELETED_SETTINGS, "alpha_start": 0.0,
                          "alpha_increment": 0.0, "alpha_cap": 0.0, "alpha_interval": 3000}
    record["network"]["aux_outputs"] = 0
    del record["config"]
    (old / "run.json").write_text(json.dumps(record))
    _, card_path = export_mod.export(old, tmp_path / "old.onnx")
    card = json.loads(card_path.read_text())
    assert card["training"]["settings"]["brake_lookahead"] == 0 and "config" not in card["training"]
    more = record["progress"]["episodes"] + 1
    assert train_mod.run(parse(["--out", str(old), "--resume", "--episodes", str(more), "--quiet"])) == 0
    resumed = json.loads((old / "run.json").read_text())
    assert resumed["method"] == "imitation" and "brake_lookahead" not in resumed["settings"]
    assert resumed["progress"]["episodes"] == more


def test_an_ensemble_exports_as_one_graph_of_the_mean_q(trained, tmp_path):
    """Several weights (here the run's final and best) export as one graph whose Q-values are the members' mean;
    the card lists each member's training."""
    onnx_path, card_path = export_mod.export([str(trained), f"{trained}:best.pt"], tmp_path / "ens.onnx")
    card = json.loads(card_path.read_text())
    assert card["ensemble"]["members"] == 2
    assert [m["weights"] for m in card["training"]["members"]] == ["policy.pt", "best.pt"]
    assert all(m["seed"] == 3 and m["command"].startswith("tello-npe") for m in card["training"]["members"])
    nets = [export_mod.load_run(trained, w)[1] for w in ("policy.pt", "best.pt")]
    policy = Policy(onnx_path)
    image = torch.randint(0, 256, (2, 6, 32, 32), dtype=torch.uint8)
    goal = torch.randn(2, 2)
    with torch.no_grad():
        outs = [net(image, goal) for net in nets]
    for h, got in enumerate(policy.q_values(image.numpy(), goal.numpy())):
        np.testing.assert_allclose(got, ((outs[0][h] + outs[1][h]) / 2).numpy(), rtol=1e-4, atol=1e-5)


def test_an_ensemble_of_members_from_different_worlds_lists_each_world(trained, tmp_path):
    """Members that trained in different worlds (a one-camera fine-tune beside a general run) fly alike, so they
    export together; the card's world then lists each member's, and `fly` checks the camera against all of them."""
    import shutil

    from tello_npe.flight.fly import trained_camera_range

    other = tmp_path / "narrow"
    shutil.copytree(trained, other)
    record = json.loads((other / "run.json").read_text())
    record["env"]["world"]["ranges"]["diagonal_fov_deg"] = [62.0, 70.0]
    (other / "run.json").write_text(json.dumps(record))
    _, same_path = export_mod.export([trained, f"{trained}:best.pt"], tmp_path / "same.onnx")
    assert "members" not in json.loads(same_path.read_text())["world"]  # one world: nothing to list
    _, card_path = export_mod.export([trained, other], tmp_path / "mixed.onnx")
    world = json.loads(card_path.read_text())["world"]
    assert [m["ranges"]["diagonal_fov_deg"] for m in world["members"]][1] == [62.0, 70.0]
    lo, hi = trained_camera_range(world)[0]["diagonal_fov_deg"]
    assert lo <= 62.0 and hi >= trained_camera_range(world["members"][0])[0]["diagonal_fov_deg"][1]


def test_an_ensemble_of_runs_that_fly_differently_is_refused(trained, tmp_path):
    import shutil

    other = tmp_path / "other"
    shutil.copytree(trained, other)
    record = json.loads((other / "run.json").read_text())
    record["env"]["step_seconds"] = 0.5
    (other / "run.json").write_text(json.dumps(record))
    with pytest.raises(ValueError, match=r"other/run.json: env.step_seconds is 0.5"):
        export_mod.export([trained, other], tmp_path / "bad.onnx")


def test_mirror_augmented_training_and_a_mirrored_export(tmp_path):
    """--mirror-augment trains (imitation alone, so no s' is sampled), and --mirror exports one graph that the
    runtime reads as the mean of the network on the observation and on its mirror."""
    out = tmp_path / "mirror"
    args = parse(["--arena", "simple", "--episodes", "3", "--seed", "4", "--out", str(out), "--quiet"] + TINY)
    assert train_mod.run(args) == 0
    record = json.loads((out / "run.json").read_text())
    assert record["settings"]["mirror_augment"] == 0.5 and record["progress"]["grad_steps"] > 0
    onnx_path, card_path = export_mod.export(out, tmp_path / "m.onnx", mirror=True)
    assert "MirroredQ" in json.loads(card_path.read_text())["mirror"]["combine"]
    _, net = export_mod.load_run(out)
    image = torch.randint(0, 256, (2, 6, 32, 32), dtype=torch.uint8)
    goal = torch.randn(2, 2)
    with torch.no_grad():
        direct = net(image, goal)
        mirrored = net(torch.flip(image, dims=[-1]), goal * torch.tensor([1.0, -1.0]))
    fwd, lat = Policy(onnx_path).q_values(image.numpy(), goal.numpy())
    np.testing.assert_allclose(fwd, ((direct[0] + mirrored[0]) / 2).numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(lat, ((direct[1] + torch.flip(mirrored[1], dims=[-1])) / 2).numpy(),
                               rtol=1e-4, atol=1e-5)
