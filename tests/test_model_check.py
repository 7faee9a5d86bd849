"""Models checked by running them: a graph may declare one output and compute another (onnxruntime only warns,
and the runtime mutes its warnings), so the runtime runs one inference on a synthetic observation and holds
every output to the card; a non-finite Q in flight lands.

The lying models (sim/lying_models.py) are small ONNX graphs, each with a card that matches its declared inputs
and outputs exactly (the checks of the card alone pass them all).
"""

from __future__ import annotations

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")

from tello_npe.flight.fly import EXIT_ABORTED, EXIT_REFUSED  # noqa: E402
from tello_npe.flight.reference_policy import build  # noqa: E402
from tello_npe.flight.supervisor import State  # noqa: E402
from tello_npe.policy.runtime import ModelCardError, ModelOutputError, Policy  # noqa: E402

from sim.lying_models import SIZE, STACK, double_precision, fixed_batch, nan_when_near, one_column  # noqa: E402


# -- refused before takeoff ---------------------------------------------------------------------------------


@pytest.mark.parametrize("make, message", [
    (one_column, "output q_forward (forward) has shape [1, 1] for 1 sample(s)"),
    (fixed_batch, "output q_forward (forward) has shape [1, 5] for 2 sample(s)"),
    (double_precision, ""),
    (lambda p: build(p, image_size=SIZE, frame_stack=STACK, nan=True), "is not finite on a synthetic observation"),
], ids=["one-column", "fixed-batch", "float64", "all-nan"])
def test_a_lying_model_is_refused_by_running_it(tmp_path, make, message):
    path = make(tmp_path / "liar.onnx")
    with pytest.raises(ModelCardError) as e:
        Policy(path)
    assert message in str(e.value), str(e.value)
    assert str(path) in str(e.value)


def test_the_one_column_liar_passes_every_check_of_the_card_alone(tmp_path):
    """What the runtime did before: the card and the declared graph agree, onnxruntime runs it (and only warns):
    the flight would read level 0 of one value, full speed backwards."""
    import onnxruntime as ort

    path = one_column(tmp_path / "liar.onnx")
    options = ort.SessionOptions()
    options.log_severity_level = 3
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    assert [o.shape for o in session.get_outputs()] == [[None, 5], [None, 5]]
    out = session.run(None, {"image": np.zeros((1, 12, SIZE, SIZE), np.uint8), "goal": np.zeros((1, 2), np.float32)})
    assert out[0].shape == (1, 1) and int(np.argmax(out[0][0])) == 0


def test_honest_models_pass_and_a_shape_change_in_flight_raises(tmp_path):
    policy = Policy(build(tmp_path / "seeker.onnx", image_size=SIZE, frame_stack=STACK))
    image, goal = policy.synthetic_observation(1)
    assert image.shape == (1, 12, SIZE, SIZE) and image.dtype == np.uint8 and goal.shape == (1, 2)
    assert np.all(np.isfinite(policy.q_values(image[0], goal[0])[0]))

    class Shrinking:  # a session whose outputs change shape after preflight
        def run(self, names, feeds):
            return [np.zeros((1, 1), np.float32), np.zeros((1, 1), np.float32)]

    policy.session = Shrinking()
    with pytest.raises(ModelOutputError, match=r"has shape \[1, 1\]"):
        policy.act(image[0], goal[0])


def test_the_shipped_models_pass():
    from tello_npe.policy.runtime import DEFAULT_MODEL

    for path in sorted(DEFAULT_MODEL.parent.glob("*.onnx")):
        Policy(path)


# -- the flight: refuses, or lands ---------------------------------------------------------------------------


def _flight(tmp_path, policy, model_error=None):
    from test_fly_loop import _flight as stand_in_flight

    return stand_in_flight(tmp_path, {}, policy=policy, model_error=model_error)


def test_fly_refuses_a_lying_model_before_takeoff(tmp_path):
    """As `fly` does: the load error is the model error, and preflight refuses; nothing is sent."""
    with pytest.raises(ModelCardError) as e:
        Policy(one_column(tmp_path / "liar.onnx"))
    flight, drone, stop = _flight(tmp_path, None, model_error=str(e.value))
    try:
        code = flight.run()
    finally:
        stop.set()
    assert code == EXIT_REFUSED and drone.sent == []
    assert str(flight.supervisor.outcome).startswith("refused: model invalid:") and "shape [1, 1]" in \
        str(flight.supervisor.outcome)


def test_a_non_finite_q_in_flight_lands_at_once(tmp_path):
    """Finite on the synthetic observation (the goal 2 m ahead), NaN within 1.5 m of the goal: the flight lands
    on the first NaN, never flies a command read from it, and says why."""
    from tello_npe.flight import log as flog
    from tello_npe.flight.log import read_flight_log

    policy = Policy(nan_when_near(tmp_path / "nan-near.onnx"))
    flight, drone, stop = _flight(tmp_path, policy)
    try:
        code = flight.run()
    finally:
        stop.set()
    assert code == EXIT_ABORTED
    assert str(flight.supervisor.outcome) == "aborted: policy output unusable: non-finite Q-values"
    assert flight.supervisor.state is State.LANDED and flight.supervisor.nonfinite_count == 1
    data = read_flight_log(tmp_path / "loop.mcap")
    pol = [m.data for m in data.topic(flog.POLICY)]
    assert pol[-1]["finite"] is False and all(p["finite"] for p in pol[:-1])
    assert pol[-1]["distance"] < 1.5 < pol[0]["distance"]
    kinds = [c[0] for c in drone.sent]
    assert kinds[-2:] == ["rc", "land"] and drone.sent[-2] == ("rc", 0, 0, 0, 0)
