"""The policy the flight runs: an ONNX model checked against its JSON card, run with onnxruntime.

Nothing here imports torch (or anything of `tello_npe.learn`), and nothing is
ever unpickled: the model is an ONNX protobuf, the card plain JSON.

Before a model is used, the card must describe exactly the file beside it:

- the file's sha256 equals the card's `sha256`;
- the graph's inputs and outputs have the names, element types and shapes
  the card lists (batch dimension free);
- the card's `image_size`, `frame_stack`, `goal_features.stack` (1, the
  newest goal vector, where absent; or frame_stack, one per stacked frame)
  and `action_levels` agree with those shapes;
- the numbers the flight flies by are usable: `action_levels` are the
  levels `tello_npe.actions` maps to velocities (a model trained on other
  levels would fly at speeds it never learned), `max_speed`, `step_seconds`
  and `goal_features.distance_scale` (and `frame_interval`, the seconds
  between stacked frames, where the card has it) are positive and finite;
- `goal_features.input` (absent: goal) is one of tello_npe.route.GOAL_INPUTS:
  what the goal vector points at, which the flight must compute as training did.

Then the model is run, not only read: one inference on a synthetic
observation (a mid-grey frame stack and a goal 2 m ahead), as one sample and
as a batch of two, must give every output the card's shape (batch dimension
free), dtype and finite values. A graph may declare one output shape and
compute another (onnxruntime only warns, and its warnings are muted here): a
model whose real output is `[1, 1]` while the card says `[None, 5]` is refused
before takeoff, not flown into the fence. In flight, `q_values` checks every
output's shape again (`ModelOutputError`); what the flight does with a
non-finite one is the supervisor's (it lands).

Anything else raises `ModelCardError`, whose message names the file and
the field. A policy then maps one observation (the frame stack and the goal
features, exactly as `tello_npe.observation` makes them) to the Q-values of
each head and the action: the greedy one, or, where the card's optional
`decision` says so, a cautious forward level (`cautious_forward`).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import math

import numpy as np
import onnxruntime as ort

from tello_npe.actions import LEVELS
from tello_npe.route import GOAL_INPUTS

CARD_FORMAT = "tello-npe/model-card/1"
"""Value of the card's `format` field that this runtime reads."""

HEAD_NAMES = ("forward", "lateral")
"""Action heads, in the order the graph outputs them."""

DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "models" / "npe.onnx"
"""The shipped policy that `tello-npe fly` uses unless told otherwise (its card: models/npe.json)."""

_ORT_TYPES = {"uint8": "tensor(uint8)", "float32": "tensor(float)"}
_REQUIRED = ("format", "sha256", "inputs", "outputs", "image_size", "frame_stack", "action_levels", "max_speed",
             "step_seconds", "goal_features")


class ModelCardError(ValueError):
    """A model and its card do not match, or the card is malformed; the message names file and field."""


class ModelOutputError(ValueError):
    """An inference whose outputs are not what the card says (shape, dtype): no action can be read from it."""


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def resolve_model(path: str | Path | None) -> Path:
    """The model a command means: the path as given when it exists, else the same path under the project
    (`models/NAME.onnx` from any directory), else as given (its error then names it); None: DEFAULT_MODEL."""
    if path is None:
        return DEFAULT_MODEL
    p = Path(path)
    if p.exists() or p.is_absolute():
        return p
    project = DEFAULT_MODEL.parents[1] / p
    return project if project.exists() else p


def card_path_for(model_path: str | Path) -> Path:
    """models/NAME.onnx -> models/NAME.json"""
    return Path(model_path).with_suffix(".json")


def load_card(card_path: str | Path) -> dict:
    card_path = Path(card_path)
    try:
        text = card_path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ModelCardError(f"{card_path}: model card not found (expected beside the .onnx file)") from None
    try:
        card = json.loads(text)
    except json.JSONDecodeError as e:
        raise ModelCardError(f"{card_path}: not valid JSON at line {e.lineno} column {e.colno}: {e.msg}") from None
    if not isinstance(card, dict):
        raise ModelCardError(f"{card_path}: top level must be an object")
    for key in _REQUIRED:
        if key not in card:
            raise ModelCardError(f"{card_path}: missing field '{key}'")
    if card["format"] != CARD_FORMAT:
        raise ModelCardError(f"{card_path}: field 'format' is {card['format']!r}, this runtime reads {CARD_FORMAT!r}")
    return card


def _dims_match(card_shape: list, graph_shape: list) -> bool:
    """Compare shapes ignoring the batch dimension (first), which is free in both."""
    if len(card_shape) != len(graph_shape):
        return False
    return all(int(c) == g for c, g in zip(card_shape[1:], graph_shape[1:]))


def cautious_forward(q: np.ndarray, temperature: float, quantile: float) -> int:
    """The forward level to fly by when braking is likely enough, not only when it is the likeliest.

    The imitation loss trains softmax(Q / temperature) as the probability of each teacher level, and the
    students' error is to fly on at full speed where the teacher brakes (docs/training.md). Levels are
    ordered from back off (0) to full speed (4): this picks the smallest level whose cumulative probability
    reaches `quantile` (0.5: the median; smaller: more cautious). Pure.
    """
    z = np.asarray(q, dtype=np.float64).reshape(-1) / temperature
    p = np.exp(z - z.max())
    cumulative = np.cumsum(p / p.sum())
    return int(min(np.searchsorted(cumulative, quantile), len(cumulative) - 1))


DECISION_RULES = ("greedy", "cautious")


@dataclass(frozen=True)
class DecisionRule:
    """How the forward level is read from its Q-values (the card's optional `decision`; lateral is greedy)."""

    forward: str = "greedy"
    temperature: float = 1.0
    quantile: float = 0.5

    def to_card(self) -> dict:
        return {"forward": self.forward, "temperature": self.temperature, "quantile": self.quantile}

    @classmethod
    def cautious_for(cls, training_settings: dict, quantile: float) -> "DecisionRule":
        """The cautious rule at the imitation temperature the policy was trained with (a run's or card's settings)."""
        return cls("cautious", float(training_settings.get("imitation_temperature", 1.0)), float(quantile))


@dataclass(frozen=True)
class Action:
    """The greedy action: a level index per head and the Q-values it came from."""

    forward: int
    lateral: int
    q_forward: np.ndarray
    q_lateral: np.ndarray


class Policy:
    """An exported NPE-DRL policy. `Policy.load("models/NAME.onnx")` checks the card and opens the session."""

    def __init__(self, model_path: str | Path, card_path: str | Path | None = None, threads: int = 1):
        self.model_path = Path(model_path)
        self.card_path = Path(card_path) if card_path is not None else card_path_for(self.model_path)
        try:  # the model first: a wrong --model is named as given, not by the card it would have
            blob = self.model_path.read_bytes()
        except FileNotFoundError:
            raise ModelCardError(f"{self.model_path}: model file not found") from None
        except IsADirectoryError:
            raise ModelCardError(f"{self.model_path}: a directory, not a model file (.onnx)") from None
        if not self.card_path.exists():
            raise ModelCardError(f"{self.model_path}: no model card beside it ({self.card_path} not found; "
                                 "`tello-npe export` writes both)")
        self.card = load_card(self.card_path)
        digest = hashlib.sha256(blob).hexdigest()
        if digest != self.card["sha256"]:
            raise ModelCardError(
                f"{self.card_path}: field 'sha256' is {self.card['sha256']} but {self.model_path} hashes to {digest}; "
                "the card does not describe this file (re-export the model)"
            )
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(blob, sess_options=options, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types
            raise ModelCardError(f"{self.model_path}: onnxruntime cannot load the model: {e}") from None
        self._check_graph()
        self._check_flight_numbers()
        self._output_names = [self.card["outputs"][h]["name"] for h in HEAD_NAMES]
        self._image_name = self.card["inputs"]["image"]["name"]
        self._goal_name = self.card["inputs"]["goal"]["name"]
        self.image_shape = tuple(int(d) for d in self.card["inputs"]["image"]["shape"][1:])
        self.goal_shape = tuple(int(d) for d in self.card["inputs"]["goal"]["shape"][1:])
        self.decision = self._read_decision(self.card.get("decision"))
        self._output_specs = self._read_output_specs()
        self._check_by_running()

    @classmethod
    def load(cls, model_path: str | Path, **kwargs) -> "Policy":
        return cls(model_path, **kwargs)

    # -- checks ------------------------------------------------------------------------------------

    def _fail(self, field: str, problem: str) -> None:
        raise ModelCardError(f"{self.card_path}: field '{field}' {problem} (model {self.model_path})")

    def _check_graph(self) -> None:
        card = self.card
        graph_inputs = {i.name: i for i in self.session.get_inputs()}
        graph_outputs = {o.name: o for o in self.session.get_outputs()}
        for key in ("image", "goal"):
            spec = card["inputs"].get(key)
            if not isinstance(spec, dict) or not {"name", "shape", "dtype"} <= set(spec):
                self._fail(f"inputs.{key}", "must be an object with name, shape and dtype")
            node = graph_inputs.get(spec["name"])
            if node is None:
                self._fail(f"inputs.{key}.name", f"is {spec['name']!r}, graph inputs are {sorted(graph_inputs)}")
            if _ORT_TYPES.get(spec["dtype"]) != node.type:
                self._fail(f"inputs.{key}.dtype", f"is {spec['dtype']!r}, graph input has {node.type}")
            if not _dims_match(spec["shape"], node.shape):
                self._fail(f"inputs.{key}.shape", f"is {spec['shape']}, graph input has {node.shape}")
        if len(graph_inputs) != 2:
            self._fail("inputs", f"lists image and goal, the graph has inputs {sorted(graph_inputs)}")
        n_levels = len(card["action_levels"])
        for head in HEAD_NAMES:
            spec = card["outputs"].get(head)
            if not isinstance(spec, dict) or "name" not in spec:
                self._fail(f"outputs.{head}", "must be an object with a name")
            node = graph_outputs.get(spec["name"])
            if node is None:
                self._fail(f"outputs.{head}.name", f"is {spec['name']!r}, graph outputs are {sorted(graph_outputs)}")
            if node.shape[-1] != n_levels:
                self._fail("action_levels", f"has {n_levels} levels, output {spec['name']} has shape {node.shape}")
        image_shape = card["inputs"]["image"]["shape"]
        expected = [3 * int(card["frame_stack"]), int(card["image_size"]), int(card["image_size"])]
        if [int(d) for d in image_shape[1:]] != expected:
            self._fail("inputs.image.shape", f"is {image_shape}, image_size/frame_stack say [batch, {expected}]")
        stack = card["goal_features"].get("stack", 1) if isinstance(card["goal_features"], dict) else None
        if stack not in (1, card["frame_stack"]) or isinstance(stack, bool):
            self._fail("goal_features.stack", f"is {stack!r}: the goal vector stacks at the frames' times, so it "
                                              f"must be 1 or frame_stack ({card['frame_stack']})")
        goal_shape = card["inputs"]["goal"]["shape"]
        if [int(d) for d in goal_shape[1:]] != [2 * stack]:
            self._fail("inputs.goal.shape", f"is {goal_shape}, goal_features.stack {stack} says [batch, {2 * stack}]")

    def _check_flight_numbers(self) -> None:
        card = self.card
        levels = card["action_levels"]
        if not isinstance(levels, list) or [float(v) for v in levels if isinstance(v, (int, float))] != list(LEVELS):
            self._fail("action_levels", f"is {levels}, the flight maps actions to the levels {list(LEVELS)}")
        features = card["goal_features"]
        numbers = {"max_speed": card["max_speed"], "step_seconds": card["step_seconds"],
                   "goal_features.distance_scale": features.get("distance_scale") if isinstance(features, dict)
                   else None}
        if "frame_interval" in card:  # cards before frame spacing lack it: frames one step apart
            numbers["frame_interval"] = card["frame_interval"]
        for field, value in numbers.items():
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value) or value <= 0:
                self._fail(field, f"is {value!r}, must be a positive finite number")
        goal_input = features.get("input", "goal") if isinstance(features, dict) else None
        if goal_input not in GOAL_INPUTS:
            self._fail("goal_features.input", f"is {goal_input!r}, must be one of {', '.join(GOAL_INPUTS)} "
                                              "(tello_npe.route.GOAL_INPUTS)")

    def _read_output_specs(self) -> list[tuple[str, str, list, str]]:
        """(head, output name, card shape, card dtype) per head; a card without them: [batch, levels], float32."""
        n_levels = len(self.card["action_levels"])
        specs = []
        for head in HEAD_NAMES:
            spec = self.card["outputs"][head]
            shape = spec.get("shape", [None, n_levels])
            dtype = spec.get("dtype", "float32")
            if not isinstance(shape, list) or len(shape) < 2 or not all(
                    isinstance(d, int) and not isinstance(d, bool) and d > 0 for d in shape[1:]):
                self._fail(f"outputs.{head}.shape", f"is {shape!r}, must be a list [batch, dims...] of positive "
                                                    "whole numbers (batch null)")
            if shape[-1] != n_levels:
                self._fail(f"outputs.{head}.shape", f"is {shape}, must end in the {n_levels} action levels")
            if dtype not in _ORT_TYPES:
                self._fail(f"outputs.{head}.dtype", f"is {dtype!r}, must be one of {sorted(_ORT_TYPES)}")
            specs.append((head, spec["name"], shape, dtype))
        return specs

    def synthetic_observation(self, batch: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """A plausible input: a mid-grey frame stack with a faint gradient, and the goal 2 m ahead (features as
        `tello_npe.observation.goal_features` makes them), for `batch` samples."""
        c, h, w = self.image_shape
        ramp = (np.arange(h * w, dtype=np.float64).reshape(1, h, w) / max(1, h * w - 1) * 64.0 + 96.0)
        image = np.broadcast_to(ramp.astype(np.uint8), (batch, c, h, w)).copy()
        scale = float(self.card["goal_features"].get("distance_scale", 10.0))
        goal = np.tile(np.array([2.0 / scale, 0.0], np.float32), (batch, self.goal_shape[0] // 2))
        return image, goal.astype(np.float32)

    def check_outputs(self, outputs, batch: int, finite: bool = True) -> None:
        """Every output as the card says: shape (batch free), dtype, and (with `finite`) finite values."""
        for (head, name, shape, dtype), value in zip(self._output_specs, outputs):
            value = np.asarray(value)
            want = tuple(batch if d is None or k == 0 else int(d) for k, d in enumerate(shape))
            if value.shape != want:
                raise ModelOutputError(f"{self.model_path}: output {name} ({head}) has shape {list(value.shape)} "
                                       f"for {batch} sample(s), the card {self.card_path} says {shape}")
            if value.dtype != np.dtype(dtype):
                raise ModelOutputError(f"{self.model_path}: output {name} ({head}) is {value.dtype}, the card "
                                       f"{self.card_path} says {dtype}")
            if finite and not np.all(np.isfinite(value)):
                raise ModelOutputError(f"{self.model_path}: output {name} ({head}) is not finite on a synthetic "
                                       f"observation: {value.reshape(-1)[:8].tolist()}")

    def _check_by_running(self) -> None:
        """Run the model on the synthetic observation, once alone and once as a batch of two (ModelCardError)."""
        for batch in (1, 2):
            image, goal = self.synthetic_observation(batch)
            try:
                outputs = self.session.run(self._output_names, {self._image_name: image, self._goal_name: goal})
                self.check_outputs(outputs, batch)
            except ModelOutputError as e:
                raise ModelCardError(f"{e} (one inference before flight, model refused)") from None
            except Exception as e:  # onnxruntime's own errors: the graph cannot run on what the card says
                raise ModelCardError(f"{self.model_path}: one inference on a synthetic observation of the card's "
                                     f"shapes ({batch} sample(s)) failed: {type(e).__name__}: {e}") from None

    def _read_decision(self, spec) -> DecisionRule:
        if spec is None:
            return DecisionRule()
        if not isinstance(spec, dict) or spec.get("forward") not in DECISION_RULES:
            self._fail("decision.forward", f"is {spec!r}, must be an object whose 'forward' is one of {DECISION_RULES}")
        if spec["forward"] == "greedy":
            return DecisionRule()
        t, q = spec.get("temperature"), spec.get("quantile")
        for name, value, ok in (("temperature", t, lambda v: v > 0), ("quantile", q, lambda v: 0 < v < 1)):
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value) or not ok(value):
                self._fail(f"decision.{name}", f"is {value!r}, must be a finite number "
                           + ("> 0" if name == "temperature" else "strictly between 0 and 1"))
        return DecisionRule("cautious", float(t), float(q))

    def with_decision(self, decision: DecisionRule) -> "Policy":
        """This policy read by another decision rule (evaluation of a rule before it goes into a card)."""
        import copy

        other = copy.copy(self)
        other.decision = decision
        return other

    # -- inference ---------------------------------------------------------------------------------

    def q_values(self, image: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Q-values (5,) per head for one observation: image uint8 (stack*3, S, S), goal float32 (2 * goal_stack,).

        A batch (B, stack*3, S, S) / (B, 2 * goal_stack) gives (B, 5) per head.
        """
        single = image.ndim == len(self.image_shape)
        if single:
            image = image[None]
            goal = np.asarray(goal, dtype=np.float32)[None]
        if image.shape[1:] != self.image_shape or image.dtype != np.uint8:
            raise ValueError(f"Policy: image must be uint8 (.., {self.image_shape}), got {image.dtype} {image.shape}")
        goal = np.asarray(goal, dtype=np.float32)
        if goal.shape[1:] != self.goal_shape:
            raise ValueError(f"Policy: goal must be float32 (.., {self.goal_shape}), got {goal.shape}")
        q_fwd, q_lat = self.session.run(self._output_names, {self._image_name: image, self._goal_name: goal})
        self.check_outputs((q_fwd, q_lat), image.shape[0], finite=False)  # finiteness is the caller's to judge
        if single:
            return q_fwd[0], q_lat[0]
        return q_fwd, q_lat

    def act(self, image: np.ndarray, goal: np.ndarray) -> Action:
        """The action (forward level index, lateral level index) for one observation, by the card's decision."""
        q_fwd, q_lat = self.q_values(image, goal)
        d = self.decision
        forward = cautious_forward(q_fwd, d.temperature, d.quantile) if d.forward == "cautious" else int(np.argmax(q_fwd))
        return Action(forward, int(np.argmax(q_lat)), q_fwd, q_lat)

    # -- what the flight needs from the card -------------------------------------------------------

    @property
    def image_size(self) -> int:
        return int(self.card["image_size"])

    @property
    def frame_stack(self) -> int:
        return int(self.card["frame_stack"])

    @property
    def action_levels(self) -> tuple[float, ...]:
        return tuple(float(v) for v in self.card["action_levels"])

    @property
    def max_speed(self) -> float:
        return float(self.card["max_speed"])

    @property
    def step_seconds(self) -> float:
        """Seconds between decisions in training."""
        return float(self.card["step_seconds"])

    @property
    def frame_interval(self) -> float:
        """Seconds between the stacked frames (a multiple of step_seconds; cards without it: one step)."""
        return float(self.card.get("frame_interval", self.card["step_seconds"]))

    @property
    def frame_spacing(self) -> int:
        """Training steps between the stacked frames."""
        return max(1, int(round(self.frame_interval / self.step_seconds)))

    @property
    def goal_features(self) -> dict:
        return dict(self.card["goal_features"])

    @property
    def goal_input(self) -> str:
        """What the goal vector points at (tello_npe.route.GOAL_INPUTS): goal (cards before the setting), or route,
        the goal down the route through the mapped walls."""
        return str(self.card["goal_features"].get("input", "goal"))

    @property
    def goal_stack(self) -> int:
        """How many goal vectors the input stacks, at the times of the stacked frames, oldest first (1: the newest)."""
        return int(self.card["goal_features"].get("stack", 1))

    @property
    def canonical_camera(self):
        """The camera the policy sees through (`preprocessing.canonical_camera`): a measured camera's frames are
        re-projected into it (tello_npe.observation.CanonicalView). None for cards from before it existed: their
        frames are resized as they come."""
        from tello_npe.camera import CameraError, parse_camera

        table = self.card.get("preprocessing", {}).get("canonical_camera")
        if table is None:
            return None
        try:
            return parse_camera({"camera": table}, f"{self.card_path}: preprocessing.canonical_camera")
        except CameraError as e:
            raise ModelCardError(str(e)) from None

    @property
    def world(self) -> dict | None:
        """The world the policy trained in (camera and randomisation ranges), where the card records it: `world`
        (export's place), else `training.settings.world` or `env.world`; None for older cards. Not validated:
        the flight reads it defensively (`tello_npe.flight.fly.trained_camera_range`)."""
        return card_world(self.card)


def card_world(card: dict | None) -> dict | None:
    """The card's `world` table (see `Policy.world`), or None."""
    if not isinstance(card, dict):
        return None
    training = card.get("training") if isinstance(card.get("training"), dict) else {}
    settings = training.get("settings") if isinstance(training.get("settings"), dict) else {}
    env = card.get("env") if isinstance(card.get("env"), dict) else {}
    for candidate in (card.get("world"), settings.get("world"), env.get("world")):
        if isinstance(candidate, dict):
            return candidate
    return None
