"""The network, the alpha schedule and the loss, without the environment."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from tello_npe.learn.network import NetworkConfig, QNetwork
from tello_npe.learn.replay import FrameReplay
from tello_npe.learn.schedule import AlphaSchedule, linear
from tello_npe.learn.train import Learner, Settings, _field_docs


def test_alpha_schedule_paper_defaults():
    a = AlphaSchedule()
    assert a(0) == pytest.approx(0.1)
    assert a(499) == pytest.approx(0.1)
    assert a(500) == pytest.approx(0.15)
    assert a(1999) == pytest.approx(0.25)
    assert a(8000) == pytest.approx(0.9)  # 0.1 + 16 * 0.05
    assert a(7999) == pytest.approx(0.85)
    assert a(10**6) == pytest.approx(0.9)


def test_alpha_schedule_d3qn_and_settings():
    assert Settings(method="d3qn").alpha_schedule()(0) == 1.0
    assert Settings(method="d3qn").alpha_schedule()(10**5) == 1.0
    s = Settings(alpha_start=0.2, alpha_increment=0.1, alpha_interval=100, alpha_cap=0.5)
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
    s = Settings(image_size=32, frame_stack=2, alpha_start=0.0, alpha_increment=0.0, alpha_cap=0.0,
                 learning_rate=1e-3, batch_size=16, augment=True)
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
    s = Settings(image_size=32, frame_stack=2, alpha_start=0.5, alpha_increment=0.0, alpha_cap=0.5,
                 learning_rate=0.0, batch_size=16, augment=False, max_grad_norm=0)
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
    learner = Learner(Settings(image_size=32, frame_stack=2, alpha_start=0.0, alpha_increment=0.0, alpha_cap=0.0,
                               learning_rate=1e-3, batch_size=16, bf16=True))
    for _ in range(60):
        learner.update(replay.sample(16, rng), rng)
    b = replay.sample(8, rng)
    assert all(list(learner.greedy(b.obs_image[i], b.obs_goal[i])) == [4, 0] for i in range(8))


def test_td_loss_and_target_copies():
    torch.manual_seed(0)
    s = Settings(method="d3qn", image_size=32, frame_stack=2, batch_size=8, target_update_interval=3,
                 augment=False)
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
    s = Settings(method="d3qn", image_size=32, frame_stack=2, batch_size=1, augment=False, max_grad_norm=0,
                 learning_rate=0.0)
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
    s = Settings(image_size=32, frame_stack=2, batch_size=4, augment=False, learning_rate=0.0,
                 alpha_start=0.0, alpha_increment=0.0, alpha_cap=0.0, imitation_temperature=temperature)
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
    s = Settings(image_size=32, frame_stack=2, batch_size=4, augment=False, learning_rate=0.0, alpha_start=0.0,
                 alpha_increment=0.0, alpha_cap=0.0, imitation_temperature=0.2, imitation_targets="fuzzy")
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
        Learner(Settings(image_size=32, frame_stack=2, imitation_targets="soft"))


def test_every_setting_has_a_docstring():
    docs = _field_docs(Settings)
    missing = [f for f in Settings.__dataclass_fields__ if not docs.get(f)]
    assert not missing


def test_paper_preset_and_flags():
    import argparse

    from tello_npe.learn import train as train_mod

    parser = argparse.ArgumentParser()
    train_mod.add_arguments(parser)
    s = train_mod.settings_from_args(parser.parse_args(["--out", "x", "--preset", "paper", "--seed", "4"]))
    assert (s.image_size, s.frame_stack, s.batch_size, s.target_update_interval, s.seed) == (224, 4, 64, 4, 4)
    assert s.alpha_schedule()(8000) == pytest.approx(0.9) and s.teacher_act_start == 0.0
    assert QNetwork(s.network_config()).concat_features == 20_800
    # the paper: the latest frames, plain Q-logit imitation, the all-seeing teacher
    assert (s.frame_spacing, s.imitation_temperature, s.teacher_view_deg, s.teacher_memory) == (1, 1.0, 0.0, False)
    memory = train_mod.settings_from_args(parser.parse_args(["--out", "x", "--preset", "memory"]))
    assert (memory.frame_stack, memory.frame_spacing, memory.imitation_temperature, memory.teacher_view_deg,
            memory.teacher_memory) == (4, 3, 0.2, 35.0, True)
    guided = train_mod.settings_from_args(parser.parse_args(["--out", "x", "--preset", "guided"]))
    assert (guided.frame_stack, guided.frame_spacing, guided.teacher_escape, guided.teacher_view_deg) == (4, 3, "drone", 0.0)
    # the teacher flies first; imitation alone for 3,000 updates, then alpha up to 0.3
    assert [guided.alpha_schedule()(k) for k in (0, 2_999, 3_000, 20_000)] == pytest.approx([0.0, 0.0, 0.05, 0.3])
    assert (guided.teacher_act_start, guided.teacher_act_end, guided.teacher_act_steps) == (1.0, 0.0, 30_000)
    wide = train_mod.settings_from_args(parser.parse_args(["--out", "x", "--preset", "imitation-wide"]))
    assert (wide.alpha_cap, wide.teacher_repulsion_gain, wide.teacher_extra_margin, wide.teacher_swirl) == (0.0, 3.0, 0.2, 3.0)
    wide_env = train_mod.make_env("lab", wide)
    assert (wide_env.apf_params.repulsion_gain, wide_env.apf_params.tangential_gain) == (3.0, 3.0)
    assert wide_env.apf_params.safety_margin == pytest.approx(wide_env.arena.collision_clearance + 0.2)
    wide_env.close()
    authors_teacher = train_mod.settings_from_args(parser.parse_args(["--out", "x", "--teacher-view-deg", "0"]))
    assert train_mod.make_env("lab", authors_teacher).teacher_memory is False
    d = train_mod.settings_from_args(parser.parse_args(["--out", "x", "--method", "d3qn", "--no-augment"]))
    assert d.method == "d3qn" and d.augment is False and d.alpha_schedule()(0) == 1.0


def test_d3qn_never_lets_the_teacher_act_unless_told():
    import argparse

    from tello_npe.learn import train as train_mod

    parser = argparse.ArgumentParser()
    train_mod.add_arguments(parser)
    d = train_mod.settings_from_args(parser.parse_args(["--out", "x", "--method", "d3qn"]))
    assert d.teacher_act_start == 0.0 and d.teacher_act_end == 0.0 and d.eps_start == 1.0
    n = train_mod.settings_from_args(parser.parse_args(["--out", "x"]))
    assert n.method == "npe" and n.teacher_act_start > 0.0


def test_imitation_balance_weighs_rare_teacher_levels_up():
    s = Settings(image_size=32, frame_stack=2, imitation_balance=0.5)
    learner = Learner(s)
    assert learner.level_weights(0) is None  # nothing counted yet
    for _ in range(88):
        learner.count_teacher([4, 2])
    for level in range(4):
        for _ in range(3):
            learner.count_teacher([level, 2])
    w = learner.level_weights(0).numpy()
    freq = (learner.teacher_counts[0] + 1) / (learner.teacher_counts[0] + 1).sum()
    assert (freq * w).sum() == pytest.approx(1.0)  # the data's average weight stays 1
    assert w[0] / w[4] == pytest.approx((freq[4] / freq[0]) ** 0.5)
    assert w[:4].min() > 4 * w[4]
    assert Learner(Settings(image_size=32, frame_stack=2)).level_weights(0) is None  # the paper: unweighted


def test_weight_averages_follow_the_online_weights_by_their_decay():
    """average-DECAY.pt is the exponential moving average of the online weights, one lerp per update."""
    torch.manual_seed(0)
    s = Settings(image_size=32, frame_stack=2, alpha_start=0.0, alpha_increment=0.0, alpha_cap=0.0,
                 learning_rate=1e-3, batch_size=8, weight_averages="0.5,0.9")
    learner = Learner(s)
    replay, rng = _batch()
    name = "encoder.0.weight"
    expected = {d: learner.online.state_dict()[name].clone() for d in (0.5, 0.9)}
    for _ in range(5):
        learner.update(replay.sample(8, rng), rng)
        w = learner.online.state_dict()[name]
        for d in expected:
            expected[d] = d * expected[d] + (1 - d) * w
    for d, avg in learner.averages.items():
        torch.testing.assert_close(avg.state_dict()[name], expected[d])
        assert not torch.equal(avg.state_dict()[name], learner.online.state_dict()[name])
    with pytest.raises(ValueError, match="weight_averages: decay 1.0"):
        Learner(Settings(image_size=32, frame_stack=2, weight_averages="1.0"))



def test_the_learning_rate_decays_by_a_cosine_to_its_final_value():
    s = Settings(image_size=32, frame_stack=2, alpha_start=0.0, alpha_increment=0.0, alpha_cap=0.0,
                 learning_rate=1e-3, lr_final=1e-4, lr_decay_updates=4, batch_size=8)
    learner = Learner(s)
    # by hand: 1e-4 + 9e-4 * (1 + cos(pi * k / 4)) / 2
    want = [1e-3, 1e-4 + 9e-4 * (1 + math.cos(math.pi / 4)) / 2, 5.5e-4,
            1e-4 + 9e-4 * (1 + math.cos(3 * math.pi / 4)) / 2, 1e-4, 1e-4]
    assert [learner.learning_rate(k) for k in range(6)] == pytest.approx(want)
    replay, rng = _batch()
    used = [learner.update(replay.sample(8, rng), rng)["lr"] for _ in range(6)]
    assert used == pytest.approx(want)  # update k steps with the rate of k, the optimiser's own
    constant = Learner(Settings(image_size=32, frame_stack=2, learning_rate=3e-4))
    assert constant.learning_rate(10 ** 6) == 3e-4


def test_mirror_augment_trains_on_the_mirrored_batch():
    """mirror_augment 1: the update is the one on mirror_batch(batch) (TD and imitation both), and
    mirror_augment 0.5 mirrors some samples and not others."""
    from tello_npe.learn.mirror import mirror_batch

    kw = dict(image_size=32, frame_stack=2, alpha_start=0.3, alpha_increment=0.0, alpha_cap=0.3,
              learning_rate=1e-3, batch_size=16, augment=False)
    torch.manual_seed(0)
    mirrored = Learner(Settings(**kw, mirror_augment=1.0))
    torch.manual_seed(0)
    by_hand = Learner(Settings(**kw))
    replay, rng = _batch()
    batch = replay.sample(16, rng, True)
    a = mirrored.update(batch, np.random.default_rng(1))
    b = by_hand.update(mirror_batch(batch, np.ones(16, bool)), np.random.default_rng(1))
    c = Learner(Settings(**kw)).update(batch, np.random.default_rng(1))
    assert a["td"] == pytest.approx(b["td"]) and a["imitation"] == pytest.approx(b["imitation"])
    assert a["imitation"] != pytest.approx(c["imitation"])  # the mirror changed what was learned
    for p, q in zip(mirrored.online.parameters(), by_hand.online.parameters()):
        torch.testing.assert_close(p, q)
    with pytest.raises(ValueError, match="mirror_augment: Learner.update needs the training's rng"):
        mirrored.update(batch)


def test_shift_pixels_trains_on_shifted_images():
    """shift_pixels: the update sees the batch's images through shift_torch (same torch draws), and with
    shift_pixels 0 it sees them unshifted."""
    from dataclasses import replace

    from tello_npe.learn.replay import shift_torch

    kw = dict(image_size=32, frame_stack=2, alpha_start=0.3, alpha_increment=0.0, alpha_cap=0.3,
              learning_rate=1e-3, batch_size=16, augment=False)
    replay, rng = _batch()
    batch = replay.sample(16, rng, True)
    torch.manual_seed(0)
    shifted = Learner(Settings(**kw, shift_pixels=3))
    torch.manual_seed(0)
    by_hand = Learner(Settings(**kw))
    torch.manual_seed(0)
    plain = Learner(Settings(**kw))  # the same weights, shown the unshifted batch
    torch.manual_seed(7)
    a = shifted.update(batch)
    torch.manual_seed(7)
    x = shift_torch(torch.from_numpy(batch.obs_image), 3).numpy()
    x2 = shift_torch(torch.from_numpy(batch.next_image), 3).numpy()
    b = by_hand.update(replace(batch, obs_image=x, next_image=x2))
    assert a["imitation"] == pytest.approx(b["imitation"]) and a["td"] == pytest.approx(b["td"])
    assert plain.update(batch)["imitation"] != pytest.approx(a["imitation"])


def test_mirrored_lateral_labels_get_symmetric_level_weights():
    s = Settings(image_size=32, frame_stack=2, imitation_balance=1.0, mirror_augment=0.5)
    learner = Learner(s)
    for _ in range(30):
        learner.count_teacher([4, 0])  # forward full speed, lateral always hard right
    lateral = learner.level_weights(1).numpy()
    assert lateral == pytest.approx(lateral[::-1])  # half the labels trained on are mirrored: hard left too
    assert lateral[0] < lateral[2]  # and the common levels still weigh less than the rare ones
    assert learner.level_weights(0).numpy()[4] < learner.level_weights(0).numpy()[0]  # forward: unmirrored
