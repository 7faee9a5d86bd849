"""A hand-written reference policy, exported like a trained one: it steers by the goal vector only.

It exists to test and benchmark the flight machinery (loop, supervisor, logs,
`--sim`) independently of training: an ONNX graph with exactly the trained
policies' inputs and outputs and a model card the runtime accepts, whose
Q-values prefer the levels nearest to `g * (cos(bearing), sin(bearing))`
with `g = min(1, distance / slow_radius)`. It never looks at the camera
(the image input only enters as `0 * mean(image)`), so it cannot avoid
obstacles: it is a reference for the plumbing, not a navigation policy.

Building it needs the `onnx` package (the `train` extra); flying it needs
only onnxruntime, like any exported policy.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

LEVELS = (-1.0, -0.5, 0.0, 0.5, 1.0)


def build(out: str | Path, image_size: int = 64, frame_stack: int = 4, distance_scale: float = 10.0,
          slow_radius: float = 0.75, max_speed: float = 1.0, step_seconds: float = 0.3,
          nan: bool = False, goal_stack: int = 1, goal_input: str = "goal") -> Path:
    """Write out (ONNX) and its card beside it; returns the ONNX path. `nan=True`: every Q-value is NaN.

    `goal_stack` > 1 takes the goal vectors at the times of every stacked frame (card `goal_features.stack`)
    and steers by the newest, the last two features, as trained policies order them. `goal_input` is the card's
    `goal_features.input` (tello_npe.route.GOAL_INPUTS): what the flight feeds as the goal vector.
    """
    import numpy as np
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    c = lambda name, value: numpy_helper.from_array(np.asarray(value, dtype=np.float32), name)  # noqa: E731
    inits = [c("levels", np.array(LEVELS, np.float32)[None, :]), c("pi", [math.pi]), c("zero", [0.0]),
             c("one", [1.0]), c("dscale", [distance_scale / slow_radius]), c("nan", [math.nan if nan else 0.0]),
             helper.make_tensor("idx0", TensorProto.INT64, [1], [2 * goal_stack - 2]),
             helper.make_tensor("idx1", TensorProto.INT64, [1], [2 * goal_stack - 1]),
             helper.make_tensor("axis1", TensorProto.INT64, [1], [1]),
             helper.make_tensor("ends", TensorProto.INT64, [1], [2 * goal_stack])]
    nodes = [
        helper.make_node("Cast", ["image"], ["imgf"], to=TensorProto.FLOAT),
        helper.make_node("ReduceMean", ["imgf"], ["imgm"], keepdims=0),
        helper.make_node("Mul", ["imgm", "zero"], ["img0"]),  # the camera enters, and weighs nothing
        helper.make_node("Slice", ["goal", "idx0", "idx1", "axis1"], ["dist"]),
        helper.make_node("Slice", ["goal", "idx1", "ends", "axis1"], ["bnorm"]),
        helper.make_node("Mul", ["bnorm", "pi"], ["bearing"]),
        helper.make_node("Mul", ["dist", "dscale"], ["g0"]),
        helper.make_node("Min", ["g0", "one"], ["g"]),
        helper.make_node("Cos", ["bearing"], ["cb"]),
        helper.make_node("Sin", ["bearing"], ["sb"]),
        helper.make_node("Mul", ["cb", "g"], ["fx"]),
        helper.make_node("Mul", ["sb", "g"], ["fy"]),
    ]
    for head, target in (("forward", "fx"), ("lateral", "fy")):
        nodes += [
            helper.make_node("Sub", ["levels", target], [f"{head}_d"]),
            helper.make_node("Mul", [f"{head}_d", f"{head}_d"], [f"{head}_d2"]),
            helper.make_node("Neg", [f"{head}_d2"], [f"{head}_q0"]),
            helper.make_node("Add", [f"{head}_q0", "img0"], [f"{head}_q1"]),
            helper.make_node("Add", [f"{head}_q1", "nan"], [f"q_{head}"]),
        ]
    graph = helper.make_graph(
        nodes, "goal_seeker",
        [helper.make_tensor_value_info("image", TensorProto.UINT8, [None, 3 * frame_stack, image_size, image_size]),
         helper.make_tensor_value_info("goal", TensorProto.FLOAT, [None, 2 * goal_stack])],
        [helper.make_tensor_value_info("q_forward", TensorProto.FLOAT, [None, len(LEVELS)]),
         helper.make_tensor_value_info("q_lateral", TensorProto.FLOAT, [None, len(LEVELS)])],
        inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="tello-npe")
    model.ir_version = 8
    onnx.checker.check_model(model)
    blob = model.SerializeToString()
    out.write_bytes(blob)
    card = {
        "format": "tello-npe/model-card/1",
        "name": out.stem,
        "model_file": out.name,
        "sha256": hashlib.sha256(blob).hexdigest(),
        "inputs": {"image": {"name": "image", "shape": [None, 3 * frame_stack, image_size, image_size],
                             "dtype": "uint8"},
                   "goal": {"name": "goal", "shape": [None, 2 * goal_stack], "dtype": "float32"}},
        "outputs": {"forward": {"name": "q_forward", "shape": [None, len(LEVELS)], "dtype": "float32"},
                    "lateral": {"name": "q_lateral", "shape": [None, len(LEVELS)], "dtype": "float32"}},
        "image_size": image_size,
        "frame_stack": frame_stack,
        "action_levels": list(LEVELS),
        "heads": ["forward", "lateral"],
        "max_speed": max_speed,
        "step_seconds": step_seconds,
        "goal_features": {"distance_scale": distance_scale, "function":
                          "tello_npe.observation.goal_features(distance, bearing, distance_scale)",
                          **({"stack": goal_stack} if goal_stack > 1 else {}),
                          **({"input": goal_input} if goal_input != "goal" else {})},
        "method": "reference (hand-written goal seeker, ignores the camera; for testing the flight machinery)",
        "arena": "any",
        "evaluation": {},
    }
    out.with_suffix(".json").write_text(json.dumps(card, indent=2) + "\n", encoding="utf-8")
    return out


if __name__ == "__main__":
    import sys

    print(build(sys.argv[1] if len(sys.argv) > 1 else "models/reference-goal-seeker.onnx"))
