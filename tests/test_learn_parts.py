"""The network, the alpha schedule and the loss, without the environment."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from tello_npe.learn.network import NetworkConfig, QNetwork
from tello_npe.learn.memory import FrameReplay
from tello_npe.learn.schedule import AlphaSchedule, linear
from tello_npe.learn.train import Learner, Settings, _field_docs


def small(**kw) -> Settings:
    """A small network with the paper's hard level targets, no mirror and no fence: what the by-hand checks
    compute."""
    return Settings(**{"image_size": 32, "frame_stack": 2, "imitation_targets": "level", "mirror_augment": 0.0,
                       "fenced": 0.0, **kw})


def test_alpha_schedule_paper_defaults():
    a = AlphaSchedule()
    assert a(0) == pytest.approx(0.1)
    assert a(499) == pytest.approx(0.1)
    assert a(500) == pytest.approx(0.15)
    assert a(1999) == pytest.approx(0.25)
    assert a(8000) == pytest.approx(0.9)  # 0.1 + 16 * 0.05
    assert a(7999) == pytest.approx(0.85)
    assert a(10**6) == pytest.approx(0.9)


def test_alpha_schedule_of_each_method():
    assert Settings(method="d3qn").alpha_schedule()(0) == 1.0
    assert Settings(method="d3qn").alpha_schedule()(10**5) == 1.0
    assert Settings().method == "imitation" and Settings().alpha_schedule()(10**6) == 0.0
    s = Settings(method="npe", alpha_start=0.2, alpha_increment=0.1, alpha_interval=100, alpha_cap=0.5)
    assert [s.alpha_schedule()(t) for t in (0, 100, 250, 1000)] == pytest.approx([0.2, 0.3, 0.4, 0.5])
    with pytest.raises(ValueError):
        AlphaSchedule(start=1.5)


def test_linear():
    assert linear(1.0, 0.0, 10, 0) == 1.0
    assert linear(1.0, 0.0, 10, 5) == pytest.approx(0.5)
    assert linear(1.0, 0.0, 10, 50) == 0.0
    assert linear(1.0, 0.2, 0, 3) == 0.2


def test_paper_layout_has_20800_features():
    net = QNetwork(NetworkConfig.paper())
    assert net.concat_features == 20_800
    q = net(torch.zeros(2, 12, 224, 224, dtype=torch.uint8), torch.zeros(2, 2))
    assert [t.shape for t in q] == [(2, 5), (2, 5)]


def _columns_read(config: NetworkConfig) -> int:
    """How many image columns, from the left, change the encoder's output (by autograd, all units kept active)."""
    net = QNetwork(config)
    with torch.no_grad():
        for m in net.encoder:
            if isinstance(m, torch.nn.Conv2d):
                m.weight.fill_(1.0)
                m.bias.fill_(1.0)
    image = torch.zeros(1, config.in_channels, config.image_size, config.image_size, requires_grad=True)
    net.encoder(image).sum().backward()
    read = image.grad.abs().sum(dim=(0, 1, 2)) > 0  # per column
    assert bool(read[0]) and bool(torch.all(read[: int(read.sum())]))  # a contiguous run from the left
    return int(read.sum())


@pytest.mark.parametrize("kernels, strides, unseen", [((8, 4), (4, 3), 4), ((8, 5), (4, 2), 0), ((8, 4), (4, 2), 4)])
def test_unseen_edge_pixels_match_what_the_encoder_reads(kernels, strides, unseen):
    config = NetworkConfig(image_size=48, conv_kernels=kernels, conv_strides=strides)
    assert config.unseen_edge_pixels == unseen
    assert _columns_read(config) == 48 - unseen


def test_unseen_edge_pixels_of_the_paper_layout_and_64_px():
    assert NetworkConfig.paper().unseen_edge_pixels == 0
    # 64 px: 15 positions after the first layer, of which the second (kernel 4, stride 3) reads 0..12: the last two
    # positions, 8 pixels, are dropped
    config = NetworkConfig(image_size=64)
    assert config.unseen_edge_pixels == 8 and _columns_read(config) == 56


def test_network_scales_uint8_inside():
    torch.manual_seed(0)
    net = QNetwork(NetworkConfig(image_size=32, frame_stack=2))
    img = torch.randint(0, 256, (3, 6, 32, 32), dtype=torch.uint8)
    goal = torch.randn(3, 2)
    a = net(img, goal)
    b = net(img.float(), goal)  # float in 0..255 (augmented batches) goes through the same scaling
    for x, y in zip(a, b):
        assert torch.allclose(x, y)


def test_dueling_mean_advantage_is_zero_offset():
    net = QNetwork(NetworkConfig(image_size=32, frame_stack=1))
    head = net.heads[0]
    h = torch.randn(4, net.trunk[-2].out_features)
    q = head(h)
    assert torch.allclose(q.mean(dim=1, keepdim=True), head.value(h), atol=1e-5)


def test_config_round_trip_and_errors():
    cfg = NetworkConfig(image_size=48, conv_channels=(16, 32), hidden=(128,))
    assert NetworkConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="same length"):
        NetworkConfig(conv_channels=(1, 2, 3))
    with pytest.raises(ValueError, match="unknown"):
        NetworkConfig.from_dict({"image_sise": 3})
    # an older run's record names the deleted depth head's size: read as today's network
    assert NetworkConfig.from_dict({**cfg.to_dict(), "aux_outputs": 0}) == cfg


def _batch(stack=2, size=32, n=40, seed=0):
    rng = np.random.default_rng(seed)
    replay = FrameReplay(200, (3, size, size), stack)
    replay.start_episode(rng.integers(0, 256, (3, size, size), dtype=np.uint8), rng.normal(size=2).astype(np.float32))
    for k in range(n):
        replay.add_step(rng.integers(0, 5, 2), np.array([4, 0]), float(rng.normal()),
                        rng.integers(0, 256, (3, size, size), dtype=np.uint8), rng.normal(size=2).astype(np.float32),
                        k == n - 1)
    return replay, rng


def test_imitation_only_learns_the_teacher():
    """With alpha = 0 the loss is pure imitation: the greedy action becomes the teacher's (4, 0)."""
    torch.manual_seed(0)
    s = small(learning_rate=1e-3, batch_size=16, augment=True)
    learner = Learner(s)
    replay, rng = _batch()
    first = learner.update(replay.sample(16, rng), rng)
    for _ in range(60):
        last = learner.update(replay.sample(16, rng), rng)
    assert first["alpha"] == 0.0 and last["imitation"] < 0.25 * first["imitation"]
    b = replay.sample(8, rng)
    for i in range(8):
        assert list(learner.greedy(b.obs_image[i], b.obs_goal[i])) == [4, 0]


def test_bf16_passes_give_the_float32_losses_and_keep_float32_weights():
    """`bf16` runs the passes in bfloat16 (autocast): the same losses to bfloat16's precision, from both the
    imitation and the TD terms, float32 weights after the step, and the teacher is still learnt."""
    torch.manual_seed(0)
    s = small(method="npe", alpha_start=0.5, alpha_increment=0.0, alpha_cap=0.5, learning_rate=0.0, batch_size=16,
              augment=False, max_grad_norm=0)
    exact, fast = Learner(s), Learner(dataclasses.replace(s, bf16=True))
    fast.online.load_state_dict(exact.online.state_dict())
    fast.target.load_state_dict(exact.target.state_dict())
    replay, rng = _batch()
    batch = replay.sample(16, rng)
    a, b = exact.update(batch, rng), fast.update(batch, rng)
    for key in ("td", "imitation", "loss"):
        assert b[key] == pytest.approx(a[key], rel=0.03), key
        assert b[key] != a[key], key  # really computed in bfloat16, not silently float32
    assert all(p.dtype == torch.float32 for p in fast.online.parameters())
    torch.manual_seed(0)
    learner = Learner(small(learning_rate=1e-3, batch_size=16, bf16=True))
    for _ in range(60):
        learner.update(replay.sample(16, rng), rng)
    b = replay.sample(8, rng)
    assert all(list(learner.greedy(b.obs_image[i], b.obs_goal[i])) == [4, 0] for i in range(8))


def test_td_loss_and_target_copies():
    torch.manual_seed(0)
    s = small(method="d3qn", batch_size=8, target_update_interval=3, augment=False)
    learner = Learner(s)
    replay, rng = _batch()
    out = learner.update(replay.sample(8, rng), rng)
    assert out["alpha"] == 1.0 and out["imitation"] == 0.0 and out["loss"] == pytest.approx(out["td"])
    differs = lambda: any(not torch.equal(a, b) for a, b in  # noqa: E731
                          zip(learner.online.state_dict().values(), learner.target.state_dict().values()))
    assert differs()  # one update, no copy yet
    learner.update(replay.sample(8, rng), rng)
    learner.update(replay.sample(8, rng), rng)
    assert not differs()  # copied at the third gradient step


def test_double_dqn_target_by_hand():
    """TD on one transition equals (Q(s,a) - (r + g Q_target(s', argmax Q_online(s'))))^2 summed over heads."""
    torch.manual_seed(0)
    s = small(method="d3qn", batch_size=1, augment=False, max_grad_norm=0, learning_rate=0.0)
    learner = Learner(s)
    for p in learner.target.parameters():
        p.data.add_(0.01 * torch.randn_like(p))  # make target differ from online
    replay, rng = _batch()
    b = replay.sample(1, rng)
    x, g = torch.from_numpy(b.obs_image), torch.from_numpy(b.obs_goal)
    x2, g2 = torch.from_numpy(b.next_image), torch.from_numpy(b.next_goal)
    with torch.no_grad():
        q, qn, qt = learner.online(x, g), learner.online(x2, g2), learner.target(x2, g2)
    expected = 0.0
    for h in range(2):
        y = b.reward[0] + s.gamma * (1 - b.terminated[0]) * qt[h][0, int(qn[h][0].argmax())]
        expected += float((q[h][0, b.action[0, h]] - y) ** 2)
    out = learner.update(b, rng)
    assert out["td"] == pytest.approx(expected, rel=1e-4)


@pytest.mark.parametrize("temperature", [1.0, 0.2])
def test_imitation_loss_by_hand(temperature):
    """Imitation = sum over heads of CE(Q / temperature, teacher level); the paper's is temperature 1."""
    torch.manual_seed(0)
    s = small(batch_size=4, augment=False, learning_rate=0.0, imitation_temperature=temperature)
    learner = Learner(s)
    replay, rng = _batch()
    b = replay.sample(4, rng)
    with torch.no_grad():
        q = learner.online(torch.from_numpy(b.obs_image), torch.from_numpy(b.obs_goal))
    expected = 0.0
    for h in range(2):
        logits = q[h].numpy().astype(np.float64) / temperature
        logp = logits - logits.max(axis=1, keepdims=True)
        logp -= np.log(np.exp(logp).sum(axis=1, keepdims=True))
        expected += -np.mean(logp[np.arange(4), b.teacher[:, h]])
    out = learner.update(b, rng)
    assert out["alpha"] == 0.0 and out["loss"] == pytest.approx(out["imitation"])
    assert out["imitation"] == pytest.approx(expected, rel=1e-4)
    assert math.isnan(out["td"])  # alpha 0: the passes over s' are skipped, TD reported as not computed


def test_fuzzy_imitation_targets_by_hand():
    """--imitation-targets fuzzy: CE(Q / temperature) against the memberships of the teacher's velocity."""
    from tello_npe.fuzzy import memberships

    torch.manual_seed(0)
    s = small(batch_size=4, augment=False, learning_rate=0.0, imitation_temperature=0.2, imitation_targets="fuzzy")
    learner = Learner(s)
    replay, rng = _batch()
    b = replay.sample(4, rng)
    with pytest.raises(ValueError, match="lacks the teacher's velocity"):
        learner.update(b, rng)  # the memory was filled without velocities
    b.teacher_velocity = np.array([[0.9, -0.25], [0.6, 0.0], [1.0, 0.1], [-0.4, 0.8]], dtype=np.float32)
    with torch.no_grad():
        q = learner.online(torch.from_numpy(b.obs_image), torch.from_numpy(b.obs_goal))
    expected = 0.0
    for h in range(2):
        logits = q[h].numpy().astype(np.float64) / 0.2
        logp = logits - logits.max(axis=1, keepdims=True)
        logp -= np.log(np.exp(logp).sum(axis=1, keepdims=True))
        expected += -np.mean((memberships(b.teacher_velocity[:, h]) * logp).sum(axis=1))
    out = learner.update(b, rng)
    assert out["imitation"] == pytest.approx(expected, rel=1e-4)
    with pytest.raises(ValueError, match="imitation_targets: 'soft' is none of"):
        Learner(small(imitation_targets="soft"))


def test_every_setting_has_a_docstring():
    docs = _field_docs(Settings)
    missing = [f for f in Settings.__dataclass_fields__ if not docs.get(f)]
    assert not missing


def _parse(argv):
    import argparse

    from tello_npe.learn import train as train_mod

    parser = argparse.ArgumentParser()
    train_mod.add_arguments(parser)
    return train_mod.settings_from_args(parser.parse_args(["--out", "x"] + argv))


def test_the_paper_and_guided_recipes_and_flags():
    from tello_npe.learn import train as train_mod

    s = _parse(["--config", "paper", "--seed", "4"])
    assert (s.image_size, s.frame_stack, s.batch_size, s.target_update_interval, s.seed) == (224, 4, 64, 4, 4)
    assert s.method == "npe" and s.alpha_schedule()(8000) == pytest.approx(0.9) and s.teacher_act_start == 0.0
    assert QNetwork(s.network_config()).concat_features == 20_800
    # the paper: the latest frames, plain Q-logit imitation of the levels, no mirror
    assert (s.frame_spacing, s.imitation_temperature, s.imitation_targets, s.mirror_augment) == (1, 1.0, "level", 0.0)
    guided = _parse(["--config", "guided"])
    assert (guided.frame_stack, guided.frame_spacing, guided.teacher_escape) == (4, 3, "drone")
    # the teacher flies first; imitation alone for 3,000 updates, then alpha up to 0.3
    assert [guided.alpha_schedule()(k) for k in (0, 2_999, 3_000, 20_000)] == pytest.approx([0.0, 0.0, 0.05, 0.3])
    assert (guided.teacher_act_start, guided.teacher_act_end, guided.teacher_act_steps) == (1.0, 0.0, 30_000)
    env = train_mod.make_env("lab", guided)  # the teacher: the all-seeing one, one repulsion's worth of swirl
    assert env.teacher_memory is False and env.apf_params.view_half_angle is None
    assert (env.apf_params.repulsion_gain, env.apf_params.tangential_gain) == (1.0, 1.0)
    assert env.apf_params.safety_margin == pytest.approx(env.arena.collision_clearance)
    env.close()
    d = _parse(["--method", "d3qn", "--no-augment"])
    assert d.method == "d3qn" and d.augment is False and d.alpha_schedule()(0) == 1.0


def test_d3qn_never_lets_the_teacher_act_unless_told():
    d = _parse(["--method", "d3qn"])
    assert d.teacher_act_start == 0.0 and d.teacher_act_end == 0.0 and d.eps_start == 1.0
    assert _parse(["--method", "d3qn", "--teacher-act-start", "0.5"]).teacher_act_start == 0.5
    n = _parse([])
    assert n.method == "imitation" and n.teacher_act_start > 0.0


def test_mirror_augment_trains_on_the_mirrored_batch():
    """mirror_augment 1: the update is the one on mirror_batch(batch) (TD and imitation both), and
    mirror_augment 0.5 mirrors some samples and not others."""
    from tello_npe.learn.mirror import mirror_batch

    kw = dict(method="npe", alpha_start=0.3, alpha_increment=0.0, alpha_cap=0.3, learning_rate=1e-3, batch_size=16,
              augment=False)
    torch.manual_seed(0)
    mirrored = Learner(small(**kw, mirror_augment=1.0))
    torch.manual_seed(0)
    by_hand = Learner(small(**kw))
    replay, rng = _batch()
    batch = replay.sample(16, rng, True)
    a = mirrored.update(batch, np.random.default_rng(1))
    b = by_hand.update(mirror_batch(batch, np.ones(16, bool)), np.random.default_rng(1))
    c = Learner(small(**kw)).update(batch, np.random.default_rng(1))
    assert a["td"] == pytest.approx(b["td"]) and a["imitation"] == pytest.approx(b["imitation"])
    assert a["imitation"] != pytest.approx(c["imitation"])  # the mirror changed what was learned
    for p, q in zip(mirrored.online.parameters(), by_hand.online.parameters()):
        torch.testing.assert_close(p, q)
    with pytest.raises(ValueError, match="mirror_augment: Learner.update needs the training's rng"):
        mirrored.update(batch)


# -- recipes (tello_npe/configs/train) ----------------------------------------------------------


def test_the_default_recipe_is_shipped_and_the_settings_defaults_are_it():
    from tello_npe.learn import train as train_mod

    s, record = train_mod.resolve_settings()
    assert record["name"] == "shipped" and record["builtin"] and record["overrides"] == {}
    assert s == Settings()  # the dataclass says what ships
    assert _parse([]) == Settings()
    # shipped.toml spells out every setting but the seed (given per run)
    _, values = train_mod.load_config("shipped")
    assert set(values) == {f.name for f in dataclasses.fields(Settings)} - {"seed"}


@pytest.mark.parametrize("name", ["shipped", "nominal", "guided", "d3qn", "paper", "ppo", "bc", "d3qn_lfd",
                                  "npe_paper"])
def test_every_recipe_loads_and_says_what_it_trains(name):
    """Each file loads and checks, says in its header what it trains, its method and what it reproduces, and
    comments every key whose value differs from the default (the shipped recipe's)."""
    from tello_npe.learn import train as train_mod
    from tello_npe.tomlfile import tomllib

    assert name in train_mod.config_names()
    s, record = train_mod.resolve_settings(name)
    assert record["name"] == name and record["path"] == f"tello_npe/configs/train/{name}.toml"
    path = train_mod.config_path(name)
    text = path.read_text()
    header = text.split("\n\n")[0]
    assert header.startswith(f"# {name}:") and "Method: " in header and "Reproduces" in header
    assert f"Method: {s.method}" in header
    defaults = Settings()
    for line in text.splitlines():
        if "=" in line and not line.startswith("#"):
            key = line.split("=")[0].strip()
            value = tomllib.loads(line.split("#")[0])[key]
            if value != getattr(defaults, key):
                assert "#" in line, f"{path}: {key} differs from the default without a comment"


def test_recipes_train_what_their_methods_say():
    from tello_npe.learn import train as train_mod

    settings = {n: train_mod.resolve_settings(n)[0] for n in ("shipped", "nominal", "guided", "d3qn", "paper")}
    assert {n: s.method for n, s in settings.items()} == {"shipped": "imitation", "nominal": "imitation",
                                                         "guided": "npe", "d3qn": "d3qn", "paper": "npe"}
    assert settings["nominal"].bf16 and not settings["shipped"].bf16
    assert (settings["shipped"].randomization, settings["nominal"].randomization) == ("training", "nominal")
    d3qn = settings["d3qn"]
    assert (d3qn.teacher_act_start, d3qn.teacher_act_end, d3qn.eps_start, d3qn.mirror_augment) == (0.0, 0.0, 1.0, 0.0)
    assert settings["paper"].image_size == 224


def test_a_recipe_file_with_flags_over_it(tmp_path):
    from tello_npe.learn import train as train_mod

    recipe = tmp_path / "mine.toml"
    recipe.write_text('# mine\nmethod = "npe"\nalpha_increment = 0.05\nalpha_cap = 0.2\nbatch_size = 16\n')
    s = _parse(["--config", str(recipe), "--batch-size", "8", "--seed", "5"])
    assert (s.method, s.alpha_cap, s.batch_size, s.seed) == ("npe", 0.2, 8, 5)
    assert s.buffer_size == Settings().buffer_size  # what the file leaves out is the default
    _, record = train_mod.resolve_settings(str(recipe), {"batch_size": 8})
    assert record == {"name": "mine", "path": str(recipe), "builtin": False, "overrides": {"batch_size": 8}}
    # a named recipe with a flag over it
    g = _parse(["--config", "guided", "--alpha-cap", "0.5"])
    assert g.alpha_cap == 0.5 and g.buffer_size == 100_000


@pytest.mark.parametrize("body, message", [
    ("learning_rat = 1e-3\n", "unknown key 'learning_rat' (did you mean 'learning_rate'?)"),
    ("batch_size = 3.5\n", "key 'batch_size' must be a whole number, got 3.5"),
    ("batch_size = \"32\"\n", "key 'batch_size' must be a whole number, got '32'"),
    ("bf16 = 1\n", "key 'bf16' must be true or false, got 1"),
    ("learning_rate = nan\n", "key 'learning_rate' must be a finite number, got nan"),
    ("augment = \"yes\"\n", "key 'augment' must be true or false"),
    ("arena = 3\n", "key 'arena' must be a string, got 3"),
    ("gamma = 1.5\n", "key 'gamma' must lie in [0, 1], got 1.5"),
    ("batch_size = 0\n", "key 'batch_size' must be >= 1, got 0"),
    ("method = \"dqn\"\n", "key 'method' must be one of imitation, npe, d3qn, ppo, bc, d3qn-lfd, got 'dqn'"),
    ("method = \"npe\"\n", "key 'method': method npe, but alpha never rises above 0 (alpha_start 0, "
                           "alpha_increment 0, alpha_cap 0): that is method imitation"),
    ("alpha_increment = 0.05\nalpha_cap = 0.3\n", "key 'alpha_increment': method imitation holds alpha at 0, but "
                                                 "the alpha schedule rises to 0.3"),
    ("method = \"d3qn\"\nalpha_cap = 0.3\n", "key 'alpha_cap': alpha_cap 0.3, but the alpha schedule is method "
                                             "npe's: d3qn holds alpha at 1"),
    ("image_size = 8\n", "key 'image_size': a 8 px image is too small for conv kernels 8,5"),
    ("shift_pixels = 2\n", "unknown key 'shift_pixels'"),
    ("arena = \"lab,heldout/lounge\"\n", "key 'arena': heldout/lounge is a held-out family"),
    ("batch_size = \n", "not valid TOML"),
])
def test_a_bad_recipe_is_refused_in_one_line_naming_file_and_key(tmp_path, capsys, body, message):
    from tello_npe import cli

    recipe = tmp_path / "bad.toml"
    recipe.write_text(body)
    assert cli.main(["train", "--out", str(tmp_path / "run"), "--config", str(recipe)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert err.startswith(f"error: {recipe}: ") and message in err, err
    assert not (tmp_path / "run").exists()  # refused before training


@pytest.mark.parametrize("argv, message", [
    (["--config", "nope"], "--config nope: no such recipe (named: bc, d3qn, d3qn_lfd, guided, nominal, npe_apf, "
                           "npe_paper, paper, ppo, routed, shipped"),
    (["--method", "npe"], "--method: method npe, but alpha never rises above 0 (alpha_start 0, alpha_increment 0, "
                          "alpha_cap 0): that is method imitation"),
    (["--alpha-cap", "0.3"], "--alpha-cap: alpha_cap 0.3, but the alpha schedule is method npe's: imitation holds "
                             "alpha at 0"),
    (["--config", "guided", "--alpha-increment", "0"], "--alpha-increment: method npe, but alpha never rises above 0"),
    (["--learning-rate", "-1"], "--learning-rate must be > 0, got -1.0"),
    (["--conv-kernels", "8,x"], "--conv-kernels must be comma-separated whole numbers > 0, got '8,x'"),
    (["--arena", "rooms,heldout/office"], "--arena: heldout/office is a held-out family (tello_npe/arenas/heldout/)"),
    (["--camera-margin-deg", "4"], "--camera-margin-deg: camera_margin_deg 4 must be 0, or above 0 with a camera "
                                   "file to draw around"),
])
def test_a_bad_flag_is_refused_in_one_line_naming_it(tmp_path, capsys, argv, message):
    from tello_npe import cli

    assert cli.main(["train", "--out", str(tmp_path / "run")] + argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1 and message in err, err


def test_an_older_record_reads_as_todays_settings():
    """A run record of the previous version (method npe with alpha held at 0, deleted settings at their
    do-nothing values) resumes as method imitation; one that used a deleted setting is refused."""
    from tello_npe.learn import train as train_mod

    record = {**dataclasses.asdict(Settings()), **train_mod.DELETED_SETTINGS, "method": "npe"}
    s = train_mod.from_record(record, "runs/old/run.json")
    assert s == Settings()
    with pytest.raises(train_mod.ConfigError, match=r"runs/old/run.json: brake_lookahead = 2: that setting was "):
        train_mod.from_record({**record, "brake_lookahead": 2}, "runs/old/run.json")
    # the cone-teacher round's runs (docs/lab-notes/cone-teacher-round.md) trained with a cone: refused
    with pytest.raises(train_mod.ConfigError, match=r"x: teacher_cone_deg = 60.0: that setting was deleted"):
        train_mod.from_record({**record, "teacher_cone_deg": 60.0}, "x")
    assert train_mod.from_record({**record, "teacher_cone_deg": 0.0}, "x") == Settings()
    # and the heading round's (heading-round.md), which turned the nose toward the motion
    with pytest.raises(train_mod.ConfigError, match=r"x: heading = 'follow': that setting was deleted"):
        train_mod.from_record({**record, "heading": "follow"}, "x")
    # inert alone: lr_final without a decay, the aux range without rays
    assert train_mod.from_record({**record, "lr_final": 3e-5, "aux_range": 2.0}, "x") == Settings()
    d3qn = train_mod.from_record({**record, "method": "d3qn", "alpha_start": 0.1, "alpha_cap": 0.5}, "x")
    assert d3qn.method == "d3qn" and d3qn.alpha_start == Settings().alpha_start  # unread by d3qn
    guided = train_mod.from_record({**record, "alpha_increment": 0.05, "alpha_cap": 0.3}, "x")
    assert guided.method == "npe"
    # settings newer than a record read as what the code did before them; any other missing one is refused
    older = train_mod.from_record({k: v for k, v in record.items() if k not in train_mod.ADDED_SETTINGS}, "x")
    assert (older.randomization, older.camera, older.surprise, older.init_from) == ("nominal", "", 0, "")
    with pytest.raises(train_mod.ConfigError, match="no batch_size: written by an older version"):
        train_mod.from_record({k: v for k, v in record.items() if k != "batch_size"}, "x")


def test_table_values_checks_any_dataclass():
    from dataclasses import dataclass

    from tello_npe.tomlfile import dataclass_from_table

    @dataclass
    class Thing:
        count: int = 1
        size: float = 2.0
        on: bool = False
        name: str = "a"

    assert dataclass_from_table(Thing, {"count": 3, "size": 4}, "t.toml") == Thing(3, 4.0)
    assert isinstance(dataclass_from_table(Thing, {"size": 4}, "t.toml").size, float)
    with pytest.raises(KeyError, match=r"t.toml: \[thing\] unknown key 'cont' \(did you mean 'count'\?\)"):
        dataclass_from_table(Thing, {"cont": 3}, "t.toml", "[thing] ", KeyError)
    with pytest.raises(ValueError, match="t.toml: key 'size' must be a finite number, got inf"):
        dataclass_from_table(Thing, {"size": math.inf}, "t.toml")
    with pytest.raises(ValueError, match="t.toml: key 'count' must be a whole number, got True"):
        dataclass_from_table(Thing, {"count": True}, "t.toml")


def test_fenced_training_flies_through_the_flights_fence_with_an_empty_map():
    """`fenced` 1: the training env's commands go through the flight's supervisor, handed no obstacles and the
    arena's geofence with the held-command horizon; 0, nothing supervises."""
    from tello_npe.flight.tello_link import rc_hold_seconds
    from tello_npe.learn.train import make_env

    plain, fenced = make_env("lab", small()), make_env("lab", small(fenced=1.0))
    plain.reset(seed=0)
    fenced.reset(seed=0)
    assert not plain.supervised and plain._supervisor is None
    supervisor = fenced._supervisor
    assert fenced.supervised and supervisor.obstacles == () and len(fenced.twin.layout.obstacles) > 0
    assert supervisor.hold_horizon == rc_hold_seconds(supervisor.config.link_outage)
    assert supervisor.config.geofence_margin == fenced.arena.geofence_margin
    plain.close()
    fenced.close()


def test_fenced_share_fences_that_share_of_the_episodes_drawn_by_their_seeds():
    """`fenced` 0.5: about half the episodes are fenced, the same ones for the same seeds; a share outside 0..1
    is refused by name."""
    from tello_npe.learn.train import make_env

    draws = []
    for _ in range(2):
        env = make_env("lab", small(fenced=0.5), render_frames=False)
        fenced = []
        for seed in range(40):
            env.reset(seed=seed)
            fenced.append(env._supervisor is not None)
        env.close()
        draws.append(fenced)
    assert draws[0] == draws[1] and 10 <= sum(draws[0]) <= 30, sum(draws[0])
    with pytest.raises(ValueError, match="fenced"):
        from tello_npe.learn.train import check_settings
        check_settings(small(fenced=1.5), lambda *keys: keys[0])


@pytest.mark.parametrize("goal_input", ["goal", "route"])
def test_the_card_records_the_goal_input_every_environment_was_given(goal_input):
    from tello_npe.learn.train import env_description, make_env

    s = dataclasses.replace(Settings(), goal_input=goal_input, image_size=16)
    env = make_env("halls", s)
    try:
        assert env.goal_input == goal_input
        assert env_description(env, s)["goal_features"]["input"] == goal_input
    finally:
        env.close()
