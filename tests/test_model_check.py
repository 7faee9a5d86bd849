"""Models checked by running them: a graph may declare one output and compute another (onnxruntime only warns,
and the runtime mutes its warnings), so the runtime runs one inference on a synthetic observation and holds
every output to the card; a non-finite Q in flight lands.

The lying models are small ONNX graphs made here with `onnx.helper`, each with a card that matches its
declared inputs and outputs exactly (the checks of the card alone pass them all).
"""

from __future__ import annotations

import hashlib
import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from tello_npe.flight.fly import EXIT_ABORTED, EXIT_REFUSED, Flight, FlightSettings, FrameSlot, parse_goal  # noqa: E402
from tello_npe.flight.reference_policy import LEVELS, build  # noqa: E402
from tello_npe.flight.supervisor import State, SupervisorConfig  # noqa: E402
from tello_npe.policy.runtime import ModelCardError, ModelOutputError, Policy  # noqa: E402

SIZE, STACK = 32, 4


def write_model(path: Path, nodes, inits, out_shape=(None, 5), out_type=TensorProto.FLOAT,
                batch_image=None) -> Path:
    """A graph image (uint8 [N, 12, 32, 32]), goal (float [N, 2]) -> q_forward, q_lateral declared `out_shape`,
    with a card that says exactly what the graph declares."""
    graph = helper.make_graph(
        nodes, "liar",
        [helper.make_tensor_value_info("image", TensorProto.UINT8, [batch_image, 3 * STACK, SIZE, SIZE]),
         helper.make_tensor_value_info("goal", TensorProto.FLOAT, [batch_image, 2])],
        [helper.make_tensor_value_info("q_forward", out_type, list(out_shape)),
         helper.make_tensor_value_info("q_lateral", out_type, list(out_shape))],
        inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="test")
    model.ir_version = 8
    blob = model.SerializeToString()
    path.write_bytes(blob)
    card = {
        "format": "tello-npe/model-card/1", "name": path.stem, "sha256": hashlib.sha256(blob).hexdigest(),
        "inputs": {"image": {"name": "image", "shape": [None, 3 * STACK, SIZE, SIZE], "dtype": "uint8"},
                   "goal": {"name": "goal", "shape": [None, 2], "dtype": "float32"}},
        "outputs": {"forward": {"name": "q_forward", "shape": [None, 5], "dtype": "float32"},
                    "lateral": {"name": "q_lateral", "shape": [None, 5], "dtype": "float32"}},
        "image_size": SIZE, "frame_stack": STACK, "action_levels": list(LEVELS), "max_speed": 1.0,
        "step_seconds": 0.3, "goal_features": {"distance_scale": 10.0},
    }
    path.with_suffix(".json").write_text(json.dumps(card))
    return path


def one_column(path: Path) -> Path:
    """Declares [None, 5]; computes [N, 1] (the sum of the goal features), through a Tile whose repeats come from
    the input's values, so that no shape inference sees through it and onnxruntime reports the declared shape.
    The argmax of one value is level 0: full speed backwards, whatever the drone sees."""
    nodes = [helper.make_node("ReduceSum", ["goal", "axes"], ["s"], keepdims=1),  # [N, 1]
             helper.make_node("Mul", ["goal", "zero"], ["g0"]),
             helper.make_node("Add", ["g0", "one"], ["g1"]),
             helper.make_node("ReduceMax", ["g1"], ["m"], keepdims=0),  # 1.0, known only when it runs
             helper.make_node("Cast", ["m"], ["k"], to=TensorProto.INT64),
             helper.make_node("Reshape", ["k", "one_shape"], ["k1"]),
             helper.make_node("Concat", ["k1", "k1"], ["reps"], axis=0),  # [1, 1]
             helper.make_node("Tile", ["s", "reps"], ["t"]),
             helper.make_node("Identity", ["t"], ["q_forward"]), helper.make_node("Identity", ["t"], ["q_lateral"])]
    inits = [helper.make_tensor("axes", TensorProto.INT64, [1], [1]),
             numpy_helper.from_array(np.array(0.0, np.float32), "zero"),
             numpy_helper.from_array(np.array(1.0, np.float32), "one"),
             helper.make_tensor("one_shape", TensorProto.INT64, [1], [1])]
    return write_model(path, nodes, inits)


def fixed_batch(path: Path) -> Path:
    """Declares [None, 5]; always computes [1, 5], whatever the batch."""
    q = numpy_helper.from_array(np.array([[0.0, 0.0, 0.0, 1.0, 0.0]], np.float32), "q")
    nodes = [helper.make_node("ReduceSum", ["goal"], ["g"], keepdims=0),  # the inputs enter, and weigh nothing
             helper.make_node("Mul", ["g", "zero"], ["g0"]), helper.make_node("Add", ["q", "g0"], ["q_forward"]),
             helper.make_node("Add", ["q", "g0"], ["q_lateral"])]
    return write_model(path, nodes, [q, numpy_helper.from_array(np.array(0.0, np.float32), "zero")])


def double_precision(path: Path) -> Path:
    """Q-values as float64 while the card says float32."""
    nodes = [helper.make_node("Cast", ["goal"], ["g"], to=TensorProto.DOUBLE),
             helper.make_node("Concat", ["g", "g", "g1"], ["q_forward"], axis=1),
             helper.make_node("Concat", ["g", "g", "g1"], ["q_lateral"], axis=1),
             helper.make_node("Slice", ["g", "z", "o", "o"], ["g1"])]
    inits = [helper.make_tensor("z", TensorProto.INT64, [1], [0]), helper.make_tensor("o", TensorProto.INT64, [1], [1])]
    return write_model(path, nodes, inits, out_type=TensorProto.DOUBLE)


def nan_when_near(path: Path, within_m: float = 1.5) -> Path:
    """The reference goal seeker, except that every Q is NaN once the goal is nearer than `within_m` (sqrt of a
    negative): finite on the synthetic observation (2 m), broken in flight."""
    build(path, image_size=SIZE, frame_stack=STACK)
    model = onnx.load(str(path))
    g = model.graph
    g.initializer.extend([numpy_helper.from_array(np.array([within_m / 10.0], np.float32), "near"),
                          numpy_helper.from_array(np.array([0.0], np.float32), "nil")])
    g.node.extend([helper.make_node("Sub", ["dist", "near"], ["beyond"]),
                   helper.make_node("Sqrt", ["beyond"], ["root"]),
                   helper.make_node("Mul", ["root", "nil"], ["poison"])])
    for head in ("forward", "lateral"):
        node = next(n for n in g.node if n.output and n.output[0] == f"q_{head}")
        node.output[0] = f"{head}_q2"
        g.node.append(helper.make_node("Add", [f"{head}_q2", "poison"], [f"q_{head}"]))
    # nodes must be in topological order: rebuild with the extras before the final Adds
    order = [n for n in g.node if not (n.op_type == "Add" and n.output[0].startswith("q_"))] + \
        [n for n in g.node if n.op_type == "Add" and n.output[0].startswith("q_")]
    del g.node[:]
    g.node.extend(order)
    blob = model.SerializeToString()
    path.write_bytes(blob)
    card = json.loads(path.with_suffix(".json").read_text())
    card["sha256"] = hashlib.sha256(blob).hexdigest()
    path.with_suffix(".json").write_text(json.dumps(card))
    return path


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
    from test_fly_loop import StandInDrone, StandInMotive
    from tello_npe.arena import load_arena

    arena = load_arena("lab")
    drone = StandInDrone()
    wake = threading.Event()
    frames = FrameSlot(wake)
    flight = Flight(arena=arena, goal=parse_goal("-1.5,-2.5", arena), link=drone, poses=StandInMotive(drone),
                    policy=policy, model_error=model_error, supervisor_config=SupervisorConfig(),
                    settings=FlightSettings(), drone="tello1", dry_run=False, log_path=tmp_path / "loop.mcap",
                    metadata={"twin": False, "drone": "tello1"}, obstacles=(), body_radius=0.1, wake=wake,
                    frames=frames, quiet=True)
    stop = threading.Event()

    def camera():
        rgb = np.full((72, 96, 3), 90, np.uint8)
        while not stop.wait(1 / 30):
            frames.put(rgb, time.perf_counter())

    threading.Thread(target=camera, daemon=True).start()
    return flight, drone, stop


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
