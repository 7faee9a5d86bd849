"""Methods bc and d3qn-lfd: the large-margin loss, the demonstrations' partition, the loop (with a stand-in
environment), the settings' checks and the recipes; a smoke run of each in the twin (slow)."""

import argparse
import dataclasses
import json

import numpy as np
import pytest
import torch

from tello_npe.learn import train as train_mod
from tello_npe.learn.demonstrations import collect_demonstrations, large_margin_loss, l2_penalty
from tello_npe.learn.memory import DemoReplay, FrameReplay
from tello_npe.learn.train import ConfigError, Learner, Settings

S = 4  # frame side of the memory tests


def small(**kw) -> Settings:
    return Settings(**{"image_size": 32, "frame_stack": 2, "imitation_targets": "level", "mirror_augment": 0.0,
                       "init_from": "", "augment": False, **kw})


def lfd(**kw) -> Settings:
    return small(**{"method": "d3qn-lfd", "teacher_act_start": 0.0, "teacher_act_end": 0.0, **kw})


# -- the large-margin loss ----------------------------------------------------------------------


def test_large_margin_loss_value_and_gradient_by_hand():
    """J_E = max_a (Q(s, a) + l(a_E, a)) - Q(s, a_E), l = 0.8 off the demonstrated level: its gradient raises the
    demonstrated level's Q and lowers the one that wins by the margin, and nothing else."""
    q = torch.tensor([[1.0, 2.0, 0.5, 0.0, 0.0],    # a_E = 0 loses to level 1: 2 + 0.8 - 1 = 1.8
                      [3.0, 2.0, 2.5, 0.0, 0.0],    # a_E = 0 leads by 0.5 < 0.8: 2.5 + 0.8 - 3 = 0.3
                      [0.0, 0.0, 0.0, 0.0, 5.0]],   # a_E = 4 leads by 5 >= 0.8: 0
                     requires_grad=True)
    expert = torch.tensor([0, 0, 4])
    loss = large_margin_loss(q, expert, 0.8)
    assert loss.item() == pytest.approx((1.8 + 0.3 + 0.0) / 3)
    loss.backward()
    g = q.grad.numpy()
    assert g[0, 0] == pytest.approx(-1 / 3) and g[0, 1] == pytest.approx(1 / 3)
    assert g[1, 0] == pytest.approx(-1 / 3) and g[1, 2] == pytest.approx(1 / 3)
    assert np.all(g[2] == 0)
    assert g[0, 2:].tolist() == [0, 0, 0] and g[1, [1, 3, 4]].tolist() == [0, 0, 0]
    # a margin of 0 is the plain gap to the best level; no demonstrated rows: 0 with a graph
    assert large_margin_loss(q.detach(), expert, 0.0).item() == pytest.approx((1.0 + 0.0 + 0.0) / 3)
    empty = large_margin_loss(q[:0], expert[:0], 0.8)
    assert empty.item() == 0.0 and empty.requires_grad


def _lfd_batch(n=40, seed=0):
    rng = np.random.default_rng(seed)
    replay = FrameReplay(200, (3, 32, 32), 2, overwrite=False)
    replay.start_episode(rng.integers(0, 256, (3, 32, 32), dtype=np.uint8), rng.normal(size=2).astype(np.float32))
    for k in range(n):
        replay.add_step([4, 0], [4, 0], float(rng.normal()), rng.integers(0, 256, (3, 32, 32), dtype=np.uint8),
                        rng.normal(size=2).astype(np.float32), k == n - 1)
    return replay, rng


def test_the_d3qn_lfd_loss_is_td_plus_margin_on_the_demonstrations_plus_l2():
    """loss = TD (every sample, both heads) + weight x sum over heads of J_E (demonstrated samples only) + l2 x the
    sum of the squared parameters; alpha 1, no imitation term."""
    torch.manual_seed(0)
    s = lfd(batch_size=8, learning_rate=0.0, max_grad_norm=0, lfd_margin=0.8, lfd_margin_weight=2.0, lfd_l2=1e-3)
    learner = Learner(s)
    replay, rng = _lfd_batch()
    b = replay.sample(8, rng)
    b.demo = np.array([True, True, True, False, False, True, False, False])
    b.action[~b.demo] = [[1, 3]]  # the agent's own: not what the margin pulls towards
    with torch.no_grad():
        q = learner.online(torch.from_numpy(b.obs_image), torch.from_numpy(b.obs_goal))
        l2 = float(l2_penalty(learner.online))
    shown = torch.from_numpy(b.demo)
    margin = sum(float(large_margin_loss(q[h][shown], torch.from_numpy(b.action)[shown, h], 0.8)) for h in range(2))
    out = learner.update(b, rng)
    assert out["alpha"] == 1.0 and out["imitation"] == 0.0
    assert out["margin"] == pytest.approx(margin, rel=1e-5)
    assert out["loss"] == pytest.approx(out["td"] + 2.0 * margin + 1e-3 * l2, rel=1e-5)
    # without demonstrations in the batch: no margin
    b.demo[:] = False
    assert learner.update(b, rng)["margin"] == 0.0
    # the other methods report no margin, and their loss is what it was
    assert "margin" not in Learner(small(method="d3qn", batch_size=8)).update(b, rng)


def test_the_margin_teaches_the_demonstrated_levels():
    """TD with rewards that favour nothing plus the margin: the greedy action becomes the demonstrated (4, 0)."""
    torch.manual_seed(0)
    learner = Learner(lfd(batch_size=16, learning_rate=1e-3, gamma=0.0, conv_channels="8,16", hidden="32",
                          goal_hidden=8))
    replay, rng = _lfd_batch()
    replay.rewards[:] = 0.0
    sampler = DemoReplay(replay, FrameReplay(50, (3, 32, 32), 2), 0.25)
    for _ in range(80):
        last = learner.update(sampler.sample(16, rng), rng)
    assert last["margin"] < 0.2
    b = replay.sample(8, rng)
    assert all(list(learner.greedy(b.obs_image[i], b.obs_goal[i])) == [4, 0] for i in range(8))


# -- the demonstrations' partition --------------------------------------------------------------


def _frame(tag):
    return np.full((3, S, S), tag % 256, dtype=np.uint8)


def _fill(replay, steps, start_tag=0, episode=10):
    tag = start_tag
    for k in range(steps):
        if k % episode == 0:
            replay.start_episode(_frame(tag), np.array([tag, 0], np.float32))
        tag += 1
        replay.add_step([k % 5, 2], [4, 0], 1.0, _frame(tag), np.array([tag, 0], np.float32), False, [1.0, 0.0])
    return tag


def test_the_demonstrations_are_never_overwritten_and_sampled_at_the_fraction():
    demos = FrameReplay(30, (3, S, S), stack=2, overwrite=False)
    _fill(demos, 20)
    demos.freeze()
    kept = (demos.frames.copy(), demos.actions.copy(), demos.teacher.copy(), demos.rewards.copy())
    with pytest.raises(RuntimeError, match="frozen"):
        demos.start_episode(_frame(0), np.zeros(2, np.float32))
    with pytest.raises(RuntimeError, match="frozen"):
        demos.add_step([0, 0], [0, 0], 0.0, _frame(0), np.zeros(2, np.float32), False)
    full = FrameReplay(12, (3, S, S), stack=2, overwrite=False)
    with pytest.raises(RuntimeError, match="never overwritten"):
        _fill(full, 20)
    with pytest.raises(ValueError, match="never overwritten"):
        DemoReplay(FrameReplay(30, (3, S, S), 2), FrameReplay(30, (3, S, S), 2), 0.25)

    agent = FrameReplay(25, (3, S, S), stack=2)
    mixed = DemoReplay(demos, agent, 0.25)
    rng = np.random.default_rng(0)
    b = mixed.sample(16, rng)  # the agent holds nothing yet: all from the demonstrations
    assert b.demo.all() and len(b.reward) == 16
    _fill(agent, 8, start_tag=1000)  # fewer than a batch: still all demonstrations
    assert mixed.demo_share(16) == 16
    _fill(agent, 200, start_tag=2000)  # the agent's ring wraps eight times over
    for batch_size, share in ((16, 4), (32, 8), (10, 3), (3, 1)):  # round(fraction x B), a half rounded up
        for _ in range(5):
            b = mixed.sample(batch_size, rng)
            assert b.demo.sum() == share and not b.demo[share:].any()
            # the demonstrated samples are the demonstrations' (tags below 1000), the rest the agent's
            assert (b.obs_goal[b.demo, 0] < 1000).all()
            assert (b.obs_goal[~b.demo, 0] >= 2000).all() and (b.teacher[b.demo] == [4, 0]).all()
    for before, after in zip(kept, (demos.frames, demos.actions, demos.teacher, demos.rewards)):
        np.testing.assert_array_equal(before, after)
    assert DemoReplay(demos, agent, 0.0).sample(16, rng).demo.sum() == 0
    assert DemoReplay(demos, agent, 1.0).sample(16, rng).demo.all()


# -- the loop, with a stand-in for the twin -----------------------------------------------------


class FakeEnv:
    """The environment's interface at no cost: episodes of `length` steps, the teacher always says (4, 2)."""

    def __init__(self, s, counts, length=9):
        self.shape = (3 * s.frame_stack, s.image_size, s.image_size)
        self.counts, self.length = counts, length

    def _obs(self):
        image = np.full(self.shape, (self.t * 7) % 256, dtype=np.uint8)
        return {"image": image, "goal": np.array([1.0 - self.t / 10, 0.1], np.float32)}

    def _info(self):
        return {"teacher_action": np.array([4, 2]), "teacher_velocity": np.array([1.0, 0.0], np.float32),
                "steps": self.t}

    def reset(self, seed=None):
        self.t = 0
        self.counts["resets"] += 1
        return self._obs(), self._info()

    def step(self, action):
        self.t += 1
        self.counts["validation" if self.counts["validating"] else "training"] += 1
        done = self.t >= self.length
        info = self._info()
        if done:
            info["outcome"] = "success"
        return self._obs(), 0.1, done, False, info


@pytest.fixture
def fake_twin(monkeypatch):
    counts = {"training": 0, "validation": 0, "resets": 0, "validating": False}
    monkeypatch.setattr(train_mod, "make_env", lambda arena, s, **kw: FakeEnv(s, counts))
    monkeypatch.setattr(train_mod, "env_description", lambda env, s: {"stand-in": True})
    validate = train_mod.validate

    def counted_validate(*args, **kw):
        counts["validating"] = True
        try:
            return validate(*args, **kw)
        finally:
            counts["validating"] = False

    monkeypatch.setattr(train_mod, "validate", counted_validate)
    memories = []

    class Kept(FrameReplay):
        def __init__(self, *args, **kw):
            super().__init__(*args, **kw)
            memories.append(self)

    monkeypatch.setattr(train_mod, "FrameReplay", Kept)
    return counts, memories


TINY_NET = dict(conv_channels="8,16", hidden="32", goal_hidden=8, batch_size=8, threads=1, max_minutes=0.0,
                arena="simple,lab", log_every=1000.0, checkpoint_every=2)


def test_bc_collects_its_demonstrations_then_never_steps_the_environment_again(fake_twin, tmp_path):
    counts, memories = fake_twin
    s = small(method="bc", bc_demo_steps=50, bc_updates=1500, demo_eval_updates=700, eval_episodes=1, **TINY_NET)
    record = train_mod.train(s, tmp_path / "bc", "test", quiet=True)
    # 50 steps of demonstrations: six 9-step episodes and one cut after 5; then only validation flies
    assert counts["training"] == 50 and record["demonstrations"]["steps"] == 50
    assert record["demonstrations"]["episodes"] == 6 and record["demonstrations"]["complete"] == 5
    assert counts["validation"] == 2 * 2 * 9  # after 1,000 and 1,500 updates, one episode per arena each
    assert record["progress"]["grad_steps"] == 1500 and record["progress"]["env_steps"] == 50
    assert record["status"] == "finished" and record["method"] == "bc"
    (demos,) = memories
    assert demos.frozen and not demos.overwrite and demos.transitions_added == 50
    left = demos.has_next[:demos.next_pos]  # the frames a step left (the others start or end an episode)
    assert left.sum() == 50 and (demos.teacher[:demos.next_pos][left] == [4, 2]).all()  # the teacher's actions...
    assert (demos.actions[:demos.next_pos][left] == [4, 2]).all()  # ... are the ones flown
    rows = (tmp_path / "bc" / "curves.csv").read_text().splitlines()
    phases = [line.split(",")[-2] for line in rows[1:]]
    assert phases == ["demo"] * 6 + ["learn"] * 2  # rounds of 1,000 and 500 updates
    for name in ("policy.pt", "best.pt", "checkpoint.pt", "curves.png", "run.json"):
        assert (tmp_path / "bc" / name).exists(), name


def test_d3qn_lfd_pretrains_then_plays_alone_keeping_its_demonstrations(fake_twin, tmp_path):
    counts, memories = fake_twin
    s = lfd(lfd_demo_steps=40, lfd_pretrain_updates=30, demo_eval_updates=0, episodes=4, eval_every=2,
            eval_episodes=1, train_frequency=2, demo_fraction=0.25, **TINY_NET)
    record = train_mod.train(s, tmp_path / "lfd", "test", quiet=True)
    demos, agent = memories
    assert demos.frozen and demos.transitions_added == 40 and agent.overwrite and not agent.frozen
    # self-play: 4 episodes of 9 steps, the agent flying: its own actions where the teacher's would go
    assert counts["training"] == 40 + 4 * 9 and agent.transitions_added == 36
    left = agent.has_next[:agent.next_pos]
    assert (agent.teacher[:agent.next_pos] == agent.actions[:agent.next_pos]).all()
    assert np.isnan(agent.teacher_velocity[:agent.next_pos][left]).all()
    assert not (agent.actions[:agent.next_pos][left] == [4, 2]).all()  # epsilon explores: not the teacher's action
    assert record["progress"]["grad_steps"] == 30 + 4 * 9 // 2
    rows = [line.split(",") for line in (tmp_path / "lfd" / "curves.csv").read_text().splitlines()]
    header = rows[0]
    phases = [r[header.index("phase")] for r in rows[1:]]
    assert phases == ["demo"] * 5 + ["pretrain"] + ["self-play"] * 4
    assert all(r[header.index("margin")] not in ("", "nan") for r in rows[1:] if r[header.index("phase")] != "demo")
    assert counts["validation"] == 2 * 2 * 9  # after 2 and 4 self-play episodes


# -- settings -----------------------------------------------------------------------------------


def _resolve(given, config=None):
    return train_mod.resolve_settings(config, given)[0]


@pytest.mark.parametrize("given, message", [
    ({"method": "bc", "alpha_start": 0.1}, "--alpha-start: alpha_start 0.1, but the alpha schedule is method npe's: "
                                           "bc holds alpha at 0"),
    ({"method": "d3qn-lfd", "demo_fraction": 1.5}, "--demo-fraction must lie in [0, 1], got 1.5"),
    ({"method": "d3qn-lfd", "demo_fraction": -0.1}, "--demo-fraction must lie in [0, 1], got -0.1"),
    ({"method": "d3qn-lfd", "alpha_cap": 0.5}, "d3qn-lfd holds alpha at 1"),
    ({"method": "d3qn-lfd", "teacher_act_start": 0.5}, "--teacher-act-start: method d3qn-lfd: the teacher flies the "
                                                       "demonstrations only"),
    ({"lfd_margin": 0.5}, "--lfd-margin: lfd_margin 0.5 is method d3qn-lfd's, but the method is imitation"),
    ({"method": "d3qn-lfd", "bc_demo_steps": 10}, "--bc-demo-steps: bc_demo_steps 10 is method bc's, but the method "
                                                  "is d3qn-lfd"),
    ({"method": "npe", "alpha_cap": 0.5, "alpha_increment": 0.1, "demo_eval_updates": 5},
     "--demo-eval-updates: demo_eval_updates 5 is method bc's and d3qn-lfd's, but the method is npe"),
    ({"method": "bc", "bc_demo_steps": 10}, "--bc-demo-steps: method bc: 10 demonstrated steps are fewer than one "
                                            "minibatch of 32"),
    ({"method": "d3qn-lfd", "lfd_margin": -1.0}, "--lfd-margin must be >= 0, got -1.0"),
])
def test_nonsense_is_refused(given, message):
    with pytest.raises(ConfigError) as e:
        _resolve(given)
    assert message in str(e.value), str(e.value)


def test_train_method_apf_is_refused_in_one_line(tmp_path, capsys):
    from tello_npe import cli

    assert cli.main(["train", "--out", str(tmp_path / "run"), "--method", "apf"]) == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines() == ["error: --method: method apf: the teacher needs no training: "
                                        "tello-npe eval --method apf"]
    assert not (tmp_path / "run").exists()
    recipe = tmp_path / "apf.toml"
    recipe.write_text('method = "apf"\n')
    assert cli.main(["train", "--out", str(tmp_path / "run"), "--config", str(recipe)]) == 2
    assert "method apf: the teacher needs no training" in capsys.readouterr().err


def test_method_flags_over_the_shipped_recipe():
    s = _resolve({"method": "d3qn-lfd"})
    assert (s.teacher_act_start, s.teacher_act_end, s.alpha_schedule()(10**6)) == (0.0, 0.0, 1.0)
    assert s.demo_steps() == s.lfd_demo_steps == 30_000
    b = _resolve({"method": "bc"})
    assert b.alpha_schedule()(10**6) == 0.0 and b.demo_steps() == 30_000
    assert Settings().demo_steps() == 0


def test_an_older_record_without_these_settings_reads_as_before():
    record = dataclasses.asdict(Settings())
    for key in train_mod.BC_KEYS + train_mod.LFD_KEYS + train_mod.DEMO_KEYS:
        assert key in train_mod.ADDED_SETTINGS
        del record[key]
    assert train_mod.from_record(record, "old/run.json") == Settings()
    lfd_record = dataclasses.asdict(_resolve({"method": "d3qn-lfd", "lfd_margin": 0.5}))
    assert train_mod.from_record(lfd_record, "x").lfd_margin == 0.5


def test_a_demonstrations_run_does_not_resume(tmp_path, capsys):
    from tello_npe import cli

    out = tmp_path / "bc"
    out.mkdir()
    (out / "run.json").write_text(json.dumps({"settings": dataclasses.asdict(_resolve({"method": "bc"}))}))
    assert cli.main(["train", "--out", str(out), "--resume"]) == 2
    assert "method bc: a run that learns from demonstrations does not resume" in capsys.readouterr().err


# -- the recipes of the comparison --------------------------------------------------------------


def test_the_comparison_recipes_share_the_shipped_world_network_and_a_20_minute_budget():
    shipped = train_mod.resolve_settings("shipped")[0]
    own = {"bc": {"method", "bc_demo_steps", "bc_updates", "demo_eval_updates"},
           "d3qn_lfd": {"method", "teacher_act_start", "teacher_act_end", *train_mod.LFD_KEYS, "demo_eval_updates"},
           "npe_paper": {"method", *train_mod.ALPHA_KEYS}}
    for name, keys in own.items():
        s = train_mod.resolve_settings(name)[0]
        assert s.max_minutes == 20.0 and s.init_from == ""
        assert s.teacher == "apf"  # the comparison learns from the paper's non-expert teacher; shipped: routed
        assert s.fenced == 0.0  # the shipped fine-tune's share through the flight's fence; the comparison flies free
        differ = {f.name for f in dataclasses.fields(Settings) if getattr(s, f.name) != getattr(shipped, f.name)}
        differ -= {"max_minutes", "init_from", "teacher", "fenced"}
        assert differ <= keys, (name, differ - keys)
    paper = train_mod.resolve_settings("npe_paper")[0]
    assert paper.method == "npe"
    assert [paper.alpha_schedule()(k) for k in (0, 499, 500, 1000, 7999, 8000, 10**6)] == pytest.approx(
        [0.1, 0.1, 0.15, 0.2, 0.85, 0.9, 0.9])
    lfd_s = train_mod.resolve_settings("d3qn_lfd")[0]
    assert (lfd_s.method, lfd_s.demo_fraction, lfd_s.lfd_margin) == ("d3qn-lfd", 0.25, 0.8)
    bc_s = train_mod.resolve_settings("bc")[0]
    assert bc_s.method == "bc" and bc_s.bc_demo_steps == lfd_s.lfd_demo_steps  # the same demonstrations


def test_collect_demonstrations_cuts_the_last_episode_at_the_count():
    counts = {"training": 0, "validation": 0, "resets": 0, "validating": False}
    s = small()
    envs = {"a": FakeEnv(s, counts, length=4), "b": FakeEnv(s, counts, length=4)}
    replay = FrameReplay(100, (3, 32, 32), 2, overwrite=False)
    rows = []
    summary = collect_demonstrations(envs, ["a", "b"], 0, 10, replay, on_episode=rows.append)
    assert summary["steps"] == 10 and summary["episodes"] == 3 and summary["complete"] == 2
    assert [r["outcome"] for r in rows] == ["success", "success", "cut"]
    assert [r["arena"] for r in rows] == ["a", "b", "a"]
    assert replay.num_transitions() == 10 and not replay.terminated[replay.next_pos - 2]


# -- smoke runs in the twin ---------------------------------------------------------------------

TWIN_TINY = ["--image-size", "32", "--frame-stack", "2", "--conv-channels", "8,16", "--hidden", "64",
             "--goal-hidden", "16", "--max-steps", "60", "--batch-size", "16", "--buffer-size", "3000",
             "--eval-episodes", "1", "--checkpoint-every", "2", "--threads", "1", "--init-from", "", "--surprise", "0",
             "--arena", "simple,lab", "--quiet", "--seed", "1"]


def _parse(argv):
    parser = argparse.ArgumentParser()
    train_mod.add_arguments(parser)
    return parser.parse_args(argv)


def _export(run_dir, out, *extra):
    from tello_npe.learn import export as export_mod

    parser = argparse.ArgumentParser()
    export_mod.add_arguments(parser)
    return export_mod.run(parser.parse_args([str(run_dir), "--out", str(out), *extra]))


@pytest.mark.slow
def test_bc_trains_in_the_twin_and_exports(tmp_path):
    from tello_npe.policy.runtime import Policy

    out = tmp_path / "bc"
    argv = ["--config", "bc", "--bc-demo-steps", "400", "--bc-updates", "1200", "--demo-eval-updates", "1000",
            "--max-minutes", "1", "--out", str(out)] + TWIN_TINY
    assert train_mod.run(_parse(argv)) == 0
    record = json.loads((out / "run.json").read_text())
    assert record["method"] == "bc" and record["config"]["name"] == "bc" and record["status"] == "finished"
    assert record["progress"]["env_steps"] == 400 and record["progress"]["grad_steps"] == 1200
    assert _export(out, tmp_path / "bc.onnx") == 0  # 1,200 updates: no --allow-untrained needed
    card = json.loads((tmp_path / "bc.json").read_text())
    assert card["method"] == "bc" and card["training"]["settings"]["bc_demo_steps"] == 400
    assert Policy(tmp_path / "bc.onnx").image_shape == (6, 32, 32)


@pytest.mark.slow
def test_d3qn_lfd_trains_in_the_twin_and_exports(tmp_path):
    from tello_npe.policy.runtime import Policy

    out = tmp_path / "lfd"
    argv = ["--config", "d3qn_lfd", "--lfd-demo-steps", "400", "--lfd-pretrain-updates", "300",
            "--demo-eval-updates", "300", "--episodes", "4", "--eval-every", "2", "--train-frequency", "2",
            "--max-minutes", "1", "--out", str(out)] + TWIN_TINY
    assert train_mod.run(_parse(argv)) == 0
    record = json.loads((out / "run.json").read_text())
    assert record["method"] == "d3qn-lfd" and record["status"] == "finished"
    assert record["demonstrations"]["steps"] == 400 and record["progress"]["grad_steps"] > 300
    assert record["progress"]["episodes"] == record["demonstrations"]["episodes"] + 4
    assert _export(out, tmp_path / "lfd.onnx") == 2  # fewer than 1,000 updates
    assert _export(out, tmp_path / "lfd.onnx", "--allow-untrained") == 0
    assert json.loads((tmp_path / "lfd.json").read_text())["method"] == "d3qn-lfd"
    Policy(tmp_path / "lfd.onnx")
