"""Export to ONNX + card, and the flight runtime that checks and runs it (no torch on the flight side)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from tello_npe.learn import export as export_mod
from tello_npe.learn.network import NetworkConfig, QNetwork
from tello_npe.policy.runtime import ModelCardError, Policy, sha256_file


def fake_run(tmp_path: Path, cfg: NetworkConfig, seed: int = 0) -> tuple[Path, QNetwork]:
    """A run directory as `tello-npe train` leaves it, with random weights (no environment needed)."""
    torch.manual_seed(seed)
    net = QNetwork(cfg).eval()
    run = tmp_path / "runs" / "unit"
    run.mkdir(parents=True)
    torch.save(net.state_dict(), run / "policy.pt")
    record = {
        "method": "npe", "arena": "simple", "seed": seed, "command": "tello-npe train --out runs/unit",
        "settings": {"episodes": 1}, "network": cfg.to_dict(),
        "env": {"action_levels": [-1.0, -0.5, 0.0, 0.5, 1.0], "max_speed": 1.0, "step_seconds": 0.3,
                "max_steps": 200, "goal_features": {"distance_scale": 10.0, "bearing_scale": 1 / np.pi}},
        "progress": {"episodes": 1, "env_steps": 10, "grad_steps": 0, "wall_seconds": 1.0},
    }
    (run / "run.json").write_text(json.dumps(record))
    return run, net


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("export")
    cfg = NetworkConfig(image_size=64, frame_stack=4)
    run, net = fake_run(tmp, cfg)
    onnx_path, card_path = export_mod.export(run, tmp / "models" / "unit.onnx")
    return onnx_path, card_path, net


def test_runtime_matches_torch(exported):
    onnx_path, _, net = exported
    policy = Policy(onnx_path)
    rng = np.random.default_rng(3)
    for _ in range(5):
        image = rng.integers(0, 256, (12, 64, 64), dtype=np.uint8)
        goal = rng.normal(size=2).astype(np.float32)
        with torch.no_grad():
            qf, ql = net(torch.from_numpy(image[None]), torch.from_numpy(goal[None]))
        got = policy.q_values(image, goal)
        np.testing.assert_allclose(got[0], qf[0].numpy(), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(got[1], ql[0].numpy(), rtol=1e-4, atol=1e-5)
        action = policy.act(image, goal)
        assert (action.forward, action.lateral) == (int(qf.argmax()), int(ql.argmax()))


def test_card_contents(exported):
    onnx_path, card_path, _ = exported
    card = json.loads(card_path.read_text())
    assert card["sha256"] == sha256_file(onnx_path)
    assert card["inputs"]["image"] == {"name": "image", "shape": [None, 12, 64, 64], "dtype": "uint8"}
    assert card["inputs"]["goal"]["shape"] == [None, 2]
    assert card["frame_stack"] == 4 and card["image_size"] == 64
    assert card["action_levels"] == [-1.0, -0.5, 0.0, 0.5, 1.0]
    assert card["goal_features"]["distance_scale"] == 10.0
    assert card["method"] == "npe" and card["arena"] == "simple"
    assert card["training"]["seed"] == 0 and card["training"]["command"].startswith("tello-npe train")


def _copy(exported, tmp_path, edit_card=None, edit_model=None):
    onnx_path, card_path, _ = exported
    blob = onnx_path.read_bytes()
    card = json.loads(card_path.read_text())
    if edit_card:
        edit_card(card)
    if edit_model:
        blob = edit_model(blob)
    m = tmp_path / "m.onnx"
    m.write_bytes(blob)
    (tmp_path / "m.json").write_text(json.dumps(card))
    return m


def test_refuses_wrong_sha256(exported, tmp_path):
    m = _copy(exported, tmp_path, edit_model=lambda b: b + b"\0")
    with pytest.raises(ModelCardError, match=r"m\.json: field 'sha256'"):
        Policy(m)


def test_refuses_wrong_shapes(exported, tmp_path):
    def edit(card):
        card["inputs"]["image"]["shape"] = [None, 9, 64, 64]
    with pytest.raises(ModelCardError, match=r"m\.json: field 'inputs.image.shape'"):
        Policy(_copy(exported, tmp_path, edit_card=edit))


def test_refuses_inconsistent_frame_stack(exported, tmp_path):
    def edit(card):
        card["frame_stack"] = 3
    with pytest.raises(ModelCardError, match="inputs.image.shape.*image_size/frame_stack"):
        Policy(_copy(exported, tmp_path, edit_card=edit))


@pytest.mark.parametrize("stack, message", [
    (4, r"field 'inputs.goal.shape' is \[None, 2\], goal_features.stack 4 says \[batch, 8\]"),
    (3, r"field 'goal_features.stack' is 3: .* must be 1 or frame_stack \(4\)"),
    (True, r"field 'goal_features.stack' is True")])
def test_refuses_a_goal_stack_the_graph_does_not_take(exported, tmp_path, stack, message):
    def edit(card):
        card["goal_features"]["stack"] = stack
    with pytest.raises(ModelCardError, match=message):
        Policy(_copy(exported, tmp_path, edit_card=edit))


def test_refuses_wrong_levels_dtype_and_missing(exported, tmp_path):
    def levels(card):
        card["action_levels"] = [-1, 0, 1]
    with pytest.raises(ModelCardError, match="field 'action_levels'"):
        Policy(_copy(exported, tmp_path, edit_card=levels))

    def dtype(card):
        card["inputs"]["image"]["dtype"] = "float32"
    with pytest.raises(ModelCardError, match="field 'inputs.image.dtype'"):
        Policy(_copy(exported, tmp_path, edit_card=dtype))

    def missing(card):
        del card["sha256"]
    with pytest.raises(ModelCardError, match="missing field 'sha256'"):
        Policy(_copy(exported, tmp_path, edit_card=missing))


@pytest.mark.parametrize("field, value, message", [
    ("action_levels", [-2.0, -1.0, 0.0, 1.0, 2.0], r"field 'action_levels' is \[-2.0.*the flight maps"),
    ("max_speed", 0.0, "field 'max_speed' is 0.0, must be a positive finite number"),
    ("step_seconds", float("nan"), "field 'step_seconds' is nan"),
    ("step_seconds", None, "field 'step_seconds' is None"),
    ("goal_features", {"distance_scale": -1.0}, "field 'goal_features.distance_scale' is -1.0"),
    ("frame_interval", 0, "field 'frame_interval' is 0, must be a positive finite number"),
])
def test_refuses_numbers_the_flight_cannot_fly_by(exported, tmp_path, field, value, message):
    def edit(card):
        card[field] = value
    with pytest.raises(ModelCardError, match=message):
        Policy(_copy(exported, tmp_path, edit_card=edit))


def test_refuses_card_without_step_seconds(exported, tmp_path):
    def edit(card):
        del card["step_seconds"]
    with pytest.raises(ModelCardError, match=r"m\.json: missing field 'step_seconds'"):
        Policy(_copy(exported, tmp_path, edit_card=edit))


def test_refuses_missing_or_broken_card(exported, tmp_path):
    onnx_path, _, _ = exported
    lone = tmp_path / "lone.onnx"
    lone.write_bytes(onnx_path.read_bytes())
    with pytest.raises(ModelCardError, match=r"lone\.onnx: no model card beside it \(.*lone\.json not found"):
        Policy(lone)
    (tmp_path / "lone.json").write_text("{not json")
    with pytest.raises(ModelCardError, match=r"lone\.json: not valid JSON at line 1"):
        Policy(lone)


def test_bad_observation_is_rejected(exported):
    policy = Policy(exported[0])
    with pytest.raises(ValueError, match="uint8"):
        policy.q_values(np.zeros((12, 64, 64), np.float32), np.zeros(2, np.float32))
    with pytest.raises(ValueError, match="image must be"):
        policy.q_values(np.zeros((9, 64, 64), np.uint8), np.zeros(2, np.float32))


def test_runtime_imports_no_torch():
    code = ("import sys, tello_npe.policy.runtime as r; "
            "bad = [m for m in ('torch', 'tello_npe.learn', 'pybullet', 'sim') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr


def test_frame_interval_goes_from_the_run_to_the_card_and_the_runtime(tmp_path):
    run, _ = fake_run(tmp_path, NetworkConfig(image_size=32, frame_stack=4))
    record = json.loads((run / "run.json").read_text())
    record["env"].update(frame_spacing=3, frame_interval=0.9)
    (run / "run.json").write_text(json.dumps(record))
    onnx_path, card_path = export_mod.export(run, tmp_path / "spaced.onnx")
    assert json.loads(card_path.read_text())["frame_interval"] == pytest.approx(0.9)
    policy = Policy(onnx_path)
    assert policy.frame_interval == pytest.approx(0.9) and policy.frame_spacing == 3
    # a card from before frame spacing existed: frames one step apart
    card = json.loads(card_path.read_text())
    del card["frame_interval"]
    card_path.write_text(json.dumps(card))
    old = Policy(onnx_path)
    assert old.frame_interval == pytest.approx(0.3) and old.frame_spacing == 1


def test_cautious_forward_brakes_when_braking_is_likely_enough():
    from tello_npe.policy.runtime import cautious_forward

    # softmax(q / 0.2): full speed 0.7, half speed 0.2, stop 0.1
    q = 0.2 * np.log(np.array([1e-9, 1e-9, 0.1, 0.2, 0.7]))
    assert int(np.argmax(q)) == 4
    assert cautious_forward(q, 0.2, 0.5) == 4  # the median is still full speed
    assert cautious_forward(q, 0.2, 0.25) == 3  # 0.1 + 0.2 reach 0.25 at half speed
    assert cautious_forward(q, 0.2, 0.05) == 2
    assert cautious_forward(np.array([0.0, 0, 0, 0, 10.0]), 0.2, 0.3) == 4  # a sure full speed stays full speed
    assert cautious_forward(np.array([0.0, 0, 0, 0, 0]), 1.0, 0.999999) == 4  # never beyond the last level


def test_a_card_decision_rule_is_read_checked_and_exported(exported, tmp_path):
    onnx_path, _, net = exported
    run, _ = fake_run(tmp_path, NetworkConfig(image_size=64, frame_stack=4))
    cautious_path, card_path = export_mod.export(run, tmp_path / "cautious.onnx", forward_quantile=0.2)
    card = json.loads(card_path.read_text())
    assert card["decision"] == {"forward": "cautious", "temperature": 1.0, "quantile": 0.2}
    greedy, cautious = Policy(onnx_path), Policy(cautious_path)
    assert greedy.decision.forward == "greedy" and cautious.decision.quantile == 0.2
    from tello_npe.policy.runtime import cautious_forward

    rng = np.random.default_rng(5)
    for _ in range(5):
        image = rng.integers(0, 256, (12, 64, 64), dtype=np.uint8)
        goal = rng.normal(size=2).astype(np.float32)
        a = cautious.act(image, goal)
        assert a.forward == cautious_forward(a.q_forward, 1.0, 0.2) and a.lateral == int(np.argmax(a.q_lateral))
    for bad, field in (({"forward": "bold"}, "decision.forward"),
                       ({"forward": "cautious", "temperature": 0.2, "quantile": 1.0}, "decision.quantile"),
                       ({"forward": "cautious", "temperature": -1, "quantile": 0.2}, "decision.temperature")):
        edited = _copy(exported, tmp_path, edit_card=lambda c, bad=bad: c.update(decision=bad))
        with pytest.raises(ModelCardError, match=field):
            Policy(edited)
