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


def test_the_defaults_reproduce_the_shipped_policy():
    """`tello-npe train --method npe` without learning flags trains what ships: the card's learning settings are
    the defaults (only the run's length, arenas, seed and bookkeeping were given on its command line)."""
    import dataclasses

    from tello_npe.learn.train import Settings

    trained = json.loads(card_path_for(DEFAULT_MODEL).read_text())["training"]["settings"]
    bookkeeping = {"arena", "episodes", "seed", "max_minutes", "eval_every", "eval_episodes", "log_every"}
    defaults = dataclasses.asdict(Settings())
    differ = {k: (trained[k], v) for k, v in defaults.items() if k not in bookkeeping and trained.get(k) != v}
    assert not differ, differ
