"""`tello-npe bench dqn`: our npe loop and Stable-Baselines3's DQN on the same environment and network, side by
side, for the same steps; a tiny run of both reports positive rates."""

from __future__ import annotations

import json

import numpy as np
import torch

from tello_npe import cli
from tello_npe.learn.network import QNetwork, count_parameters
from tello_npe.learn.throughput_bench import JointActions, QTrunk, bench_settings, format_report, sb3_model


def test_sb3_gets_our_trunk_and_a_joint_dueling_head_over_the_25_actions():
    s = bench_settings(episodes=1)
    assert (s.method, s.batch_size, s.train_frequency, s.alpha_start) == ("npe", 32, 3, 0.1)  # npe_paper's loop
    from tello_npe.learn.train import make_env

    env = JointActions(make_env("simple", s), s.seed)
    try:
        model = sb3_model(s, env, steps=1000)
        assert env.action_space.n == 25
        assert (model.batch_size, model.train_freq.frequency, model.buffer_size) == (32, 3, s.buffer_size)
        assert model.target_update_interval == 500 * 3  # SB3 counts env steps, ours updates
        assert model.exploration_schedule(1.0) == 0.3 and abs(model.exploration_schedule(0.0) - (0.3 - 0.25 / 5)) < 1e-9
        ours = QNetwork(s.network_config())
        q = model.q_net
        heads = sum(p.numel() for p in ours.heads.parameters())
        assert count_parameters(q.features_extractor) == count_parameters(ours) - heads
        assert count_parameters(q.q_net) == 256 * 26 + 26  # value + 25 advantages
        # the same weights give the same features: the trunk is ours, module for module
        trunk = QTrunk(env.observation_space, s.network_config().to_dict())
        trunk.load_state_dict({k: v for k, v in ours.state_dict().items() if not k.startswith("heads.")})
        image = torch.randint(0, 256, (3, 12, 48, 48), dtype=torch.uint8)
        goal = torch.rand(3, 2)
        want = ours.trunk(torch.cat([ours.encoder(image.float() / 255), ours.goal(goal)], dim=1))
        got = trunk({"image": image.float(), "goal": goal})
        assert torch.allclose(got, want, atol=1e-6)
        # action a flies (a // 5, a % 5) and episode e resets to our training layout of episode e
        obs, _ = env.reset()
        assert env.episode == 1 and obs["image"].shape == (12, 48, 48)
        _, _, _, _, info = env.step(np.int64(7))
        assert info["steps"] == 1
    finally:
        env.close()


def test_a_tiny_run_of_both_reports_positive_rates(capsys):
    assert cli.main(["bench", "dqn", "--episodes", "3", "--learning-starts", "10", "--buffer", "500", "--repeats", "2",
                     "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    ours, theirs, theirs2, ours2 = m["runs"]  # the second pair runs SB3 first
    assert ours["learner"].startswith("ours: npe") and theirs["learner"].startswith("SB3 ")
    assert ours2["learner"] == ours["learner"] and theirs2["learner"] == theirs["learner"]
    assert theirs2["env_steps"] == theirs["env_steps"]  # both SB3 runs make as many steps as our first run
    assert m["pair_ratios"] == [ours["steps_per_second"] / theirs["steps_per_second"],
                                ours2["steps_per_second"] / theirs2["steps_per_second"]]
    assert m["ratio_median"] == sum(m["pair_ratios"]) / 2
    assert theirs["env_steps"] - ours["env_steps"] in (0, 1, 2)  # SB3 steps in rounds of train_freq (3)
    for r in (ours, theirs):
        assert r["env_steps"] > 10 and r["updates"] > 0 and r["seconds"] > 0
        assert r["steps_per_second"] > 0 and r["updates_per_second"] > 0
    assert m["ours"]["steps_per_second"] == (ours["steps_per_second"] + ours2["steps_per_second"]) / 2
    assert m["sb3"]["updates_per_second"] > 0
    report = format_report(m)
    assert "batch 32, one update every 3 steps after 10, replay 500" in report
    assert "ours / SB3 (medians over 2 repeats): steps/s " in report
    assert f"their median {m['ratio_median']:.2f}x" in report
