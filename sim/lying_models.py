"""Models that lie about themselves, for the fault campaign and the tests: small ONNX graphs whose cards match
what the graphs declare (every check of the card alone passes them), while what they compute breaks it.

- `one_column`: declares [None, 5] Q-values per head, computes [N, 1] (the argmax of one value is level 0: full
  speed backwards, whatever the drone sees);
- `fixed_batch`: declares [None, 5], always computes [1, 5];
- `double_precision`: float64 Q-values where the card says float32;
- `nan_when_near`: the reference goal seeker, finite on a synthetic observation and NaN within 1.5 m of the goal
  (or, `far`, beyond a distance: NaN from takeoff on).

Needs `onnx` (the train extra); flying them needs only onnxruntime.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
from onnx import TensorProto, helper, numpy_helper

from tello_npe.flight.reference_policy import LEVELS, build

SIZE, STACK = 32, 4
"""The liars' image side and frame stack (small: they are built in tests)."""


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


def nan_when_near(path: Path, within_m: float = 1.5, far: bool = False) -> Path:
    """The reference goal seeker, except that every Q is NaN once the goal is nearer than `within_m` (sqrt of a
    negative): finite on the synthetic observation (2 m), broken in flight. `far`: NaN while the goal is farther
    than `within_m` instead (from the first decision after takeoff, when that is more than 2 m)."""
    build(path, image_size=SIZE, frame_stack=STACK)
    import onnx

    model = onnx.load(str(path))
    g = model.graph
    g.initializer.extend([numpy_helper.from_array(np.array([within_m / 10.0], np.float32), "near"),
                          numpy_helper.from_array(np.array([0.0], np.float32), "nil")])
    g.node.extend([helper.make_node("Sub", ["near", "dist"] if far else ["dist", "near"], ["beyond"]),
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


LIARS = {"one-column": one_column, "fixed-batch": fixed_batch, "float64": double_precision,
         "nan-when-near": nan_when_near, "nan-when-far": lambda path: nan_when_near(path, 3.0, far=True)}
"""name -> builder(path) -> path."""
