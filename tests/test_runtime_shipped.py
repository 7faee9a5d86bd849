"""The policy that ships in models/: its card describes its file, and it flies `simple` in the twin."""

import json

import pytest

from tello_npe.policy.runtime import DEFAULT_MODEL, Policy, card_path_for, sha256_file


@pytest.fixture(scope="module")
def shipped():
    assert DEFAULT_MODEL.exists(), f"{DEFAULT_MODEL}: the shipped policy is missing (tello-npe export ...)"
    return Policy(DEFAULT_MODEL)


def test_card_matches_file(shipped):
    card = json.loads(card_path_for(DEFAULT_MODEL).read_text())
    assert card["sha256"] == sha256_file(DEFAULT_MODEL)
    assert card["model_file"] == DEFAULT_MODEL.name
    assert card["method"] == "npe"
    assert card["training"]["command"].startswith("tello-npe train") and "--method npe" in card["training"]["command"]
    assert isinstance(card["training"]["seed"], int)
    size, stack = card["image_size"], card["frame_stack"]
    assert card["inputs"]["image"]["shape"] == [None, 3 * stack, size, size]
    assert shipped.image_shape == (3 * stack, size, size)
    for arena in ("simple", "complex"):
        result = card["evaluation"][arena]
        assert result["episodes"] == 100 and result["command"].startswith("tello-npe eval")


@pytest.mark.slow
def test_shipped_policy_succeeds_in_simple(shipped):
    from tello_npe.learn.evaluate import evaluate

    summary, results = evaluate(str(DEFAULT_MODEL), "simple", episodes=10, seed=7)
    assert summary["success_rate"] >= 0.8, results


BOOKKEEPING = {"arena", "episodes", "seed", "max_minutes", "eval_every", "eval_episodes", "log_every",
               "weight_averages", "snapshot_minutes"}
"""Settings that say how long and where a run trained and what it reported or saved, not how it learned."""

BEFORE_THEY_EXISTED = {"frame_spacing": 1, "imitation_temperature": 1.0, "imitation_balance": 0.0, "teacher_view_deg": 0.0,
                       "teacher_memory": False, "teacher_escape": "goal",
                       "teacher_repulsion_gain": 1.0, "teacher_extra_margin": 0.0, "teacher_swirl": 1.0,
                       "aux_rays": 0, "aux_range": 4.0, "aux_weight": 10.0, "imitation_targets": "level",
                       "goal_stack": False, "mirror_augment": 0.0, "lr_decay_updates": 0, "lr_final": 1e-5,
                       "shift_pixels": 0, "brake_lookahead": 0, "bf16": False}
"""What the code did before these settings were added (a card written then does not list them)."""


@pytest.mark.parametrize("model, preset", [("npe.onnx", "imitation-mirror-full"), ("npe_mirror.onnx", "imitation-mirror"),
                                           ("npe_guided.onnx", "guided"),
                                           ("npe_v1.onnx", "cpu"), ("npe_imitation.onnx", "imitation")])
def test_each_shipped_policy_is_reproduced_by_a_preset(model, preset):
    """`tello-npe train --method npe --preset P` with the card's run length, arenas and seed trains what ships:
    the card's learning settings are the preset's."""
    import dataclasses

    from tello_npe.learn.train import PRESETS, Settings

    path = DEFAULT_MODEL.parent / model
    card = json.loads(card_path_for(path).read_text())
    assert card["sha256"] == sha256_file(path) and card["method"] == "npe"
    wanted = dataclasses.asdict(Settings(**PRESETS[preset]))
    members = card["training"].get("members", [card["training"]])  # an ensemble: every member's training
    assert len(members) == card.get("ensemble", {}).get("members", 1)
    for member in members:
        assert member["command"].startswith("tello-npe train --method npe")
        trained = {**BEFORE_THEY_EXISTED, **member["settings"]}
        differ = {k: (trained.get(k), v) for k, v in wanted.items() if k not in BOOKKEEPING and trained.get(k) != v}
        assert not differ, (member["seed"], differ)
