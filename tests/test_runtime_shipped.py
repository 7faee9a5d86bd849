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
    assert card["method"] in ("imitation", "npe")  # npe: the name of imitation (alpha held at 0) before this release
    assert card["training"]["command"].startswith("tello-npe train")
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


BEFORE_THEY_EXISTED = {"frame_spacing": 1, "imitation_temperature": 1.0, "teacher_escape": "goal",
                       "imitation_targets": "level", "mirror_augment": 0.0, "bf16": False, "randomization": "nominal",
                       "camera": ""}
"""What the code did before these settings were added (a card written then does not list them). Settings deleted
since (train.DELETED_SETTINGS) must hold the value at which they did nothing: `train.from_record` checks it."""

BASELINES = {"npe_nominal": "nominal", "npe_guided": "guided", "d3qn": "d3qn", "npe_apf": "npe_apf",
             "npe_routed": "routed"}
"""Models kept as baselines -> the recipe (tello_npe/configs/train/NAME.toml) that trained them. It wins over the
recipe a card names: npe_apf's and npe_routed's cards say "shipped", the name their recipes had when they shipped."""

LEGACY_PRESETS = {"robust": "shipped"}
"""A card written before recipes were files names its preset in its command: the recipe that preset became."""


def _recipes() -> list[tuple[str, str]]:
    """(model, recipe): the baselines, and every card in models/ whose training names a built-in recipe."""
    pairs = dict(BASELINES)
    for card_path in sorted(DEFAULT_MODEL.parent.glob("*.json")):
        if card_path.name.endswith(".curves.json"):
            continue
        training = json.loads(card_path.read_text()).get("training", {})
        first = (training.get("members") or [training])[0]
        config = training.get("config") or first.get("config")
        if card_path.stem in BASELINES:
            continue
        if config and config.get("builtin"):
            pairs[card_path.stem] = config["name"]
        else:
            words = str(first.get("command", "")).split()
            preset = words[words.index("--preset") + 1] if "--preset" in words[:-1] else None
            if preset in LEGACY_PRESETS:
                pairs[card_path.stem] = LEGACY_PRESETS[preset]
    return sorted(pairs.items())


def _unread(s) -> set[str]:
    """Settings the run never read: the seed is the run's own; d3qn has no teacher to imitate; a teacher that acts
    with one probability throughout has no schedule length."""
    unread = {"seed"}
    if s.method == "d3qn":
        unread |= {"imitation_temperature", "imitation_targets", "teacher_escape", "teacher"}
    if s.teacher_act_start == s.teacher_act_end:
        unread.add("teacher_act_steps")
    return unread


@pytest.mark.parametrize("model, recipe", _recipes())
def test_each_kept_model_is_reproduced_by_its_recipe(model, recipe):
    """`tello-npe train --config RECIPE --seed S [FLAGS]` trains what the card says trained it: every member's
    recorded settings are the recipe's resolved settings with the flags the card records as its overrides (what
    a card of an older version lacks, what the code did then; the old name npe for method imitation)."""
    import dataclasses

    from tello_npe.learn.train import from_record, resolve_settings

    path = DEFAULT_MODEL.parent / f"{model}.onnx"
    if not path.exists():
        pytest.skip(f"{path}: not in models/ (yet)")
    card = json.loads(card_path_for(path).read_text())
    assert card["sha256"] == sha256_file(path)
    members = card["training"].get("members", [card["training"]])  # an ensemble: every member's training
    assert len(members) == card.get("ensemble", {}).get("members", 1)
    for member in members:
        assert member["command"].startswith("tello-npe train")
        flags = (member.get("config") or card["training"].get("config") or {}).get("overrides") or {}
        wanted = dataclasses.asdict(resolve_settings(recipe, given=flags)[0])
        trained = from_record({**BEFORE_THEY_EXISTED, **member["settings"]}, f"{card_path_for(path)}")
        ignore = _unread(trained)
        differ = {k: (getattr(trained, k), v) for k, v in wanted.items()
                  if k not in ignore and getattr(trained, k) != v}
        assert not differ, (member["seed"], differ)
