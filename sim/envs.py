"""Gymnasium environments: NPE-DRL's task in the twin, in simulated time.

Observation, actions, reward and episode ends follow the method
(REFERENCE §1); the observation and action code is the flight's own
(`tello_npe.observation`, `tello_npe.actions`).

- observation: {"image": (stack*3, S, S) uint8, oldest frame first;
                "goal": [distance / scale, bearing / pi] float32}
- action: MultiDiscrete([5, 5]) = (forward level, lateral level), levels
  `actions.LEVELS` times `max_speed`; no yaw; altitude and heading are held
  by `actions.body_command`, the flight's own.
- `supervised=True`: every command first goes through the flight's own
  supervisor clamp (`Supervisor.clamped_command`: speed caps, the keep-out
  of the mapped obstacles, the geofence, the held-command check), re-applied
  every `SUPERVISOR_TICK_S` of the step, as `fly` does at every tick: the
  twin flown as `fly --sim` flies it (`tello-npe eval --supervised`, which
  also chooses actions through the flight's shield, `supervisor_speeds`). The
  surprise boxes are not mapped: as in `fly --sim --surprise`, nothing holds
  the drone off them. With `map_obstacles=False` the supervisor is handed no
  obstacles at all: only its speed caps and the geofence act, with the
  held-command horizon, so every command near a wall is slowed as the flight
  slows it and every obstacle is the policy's to see (the training setting
  `fenced`; the keep-out in the training loop was measured to make the
  student leave its boxes to the supervisor: docs/lab-notes/
  supervised-round.md and control-round.md).
- reward: 0.1 * (previous distance - distance) - 0.002 per step; +10 and
  the end on reaching the goal; -1 and the end on a collision (clearance to
  an obstacle below the arena's collision clearance) or leaving the bounds;
  truncation at max_steps.
- info: outcome, clearance, distance, teacher_action (the APF teacher's
  action for the new state) and teacher_velocity (its continuous velocity,
  forward and left, as fractions of max_speed), path_length, energy, steps,
  kept_out_steps (the episode's steps whose command the supervisor changed;
  0 unless supervised).

Energy (our definition; the paper's formula is not public): the integral of
the squared commanded speed over time, sum(|v_cmd|^2 * dt) in m^2/s, i.e.
the work per unit mass against a linear drag of 1 s^-1. It is 0.3 per step
at 1 m/s; flying straight at full speed for 10 m costs 10.
"""

from __future__ import annotations

from typing import Any

import dataclasses
import math

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from tello_npe.actions import N_LEVELS, body_command
from tello_npe.apf import APFParams, apf_velocity, in_view, remembered, velocity_levels
from tello_npe.arena import DEFAULT_ALTITUDE, Arena, load_arena
from tello_npe.geometry import bearing_of_nearest, goal_vector, world_to_body
from tello_npe.camera import CameraParams, same_view
from tello_npe.flight.shield import speeds_under
from tello_npe.flight.supervisor import Geofence, Supervisor, SupervisorConfig
from tello_npe.flight.tello_link import rc_hold_seconds
from tello_npe.observation import DEFAULT_DISTANCE_SCALE, CanonicalView, FrameStack, goal_features, preprocess_frame
from tello_npe.route import RouteField, WallRoute, check_goal_input, check_teacher, mapped_walls
from sim.randomize import NOMINAL, Conditions, Randomization, apply_picture, light_direction, palette_colors
from sim.surprise import surprise_layout
from sim.twin import MotionParams, Twin

SUPERVISOR_TICK_S = 0.1
"""s: how often a supervised step re-clamps its command at the new pose (the flight does at every video frame,
33 ms; a tenth of a second moves the drone at most 0.1 m, less than the keep-out's 0.15 m)."""


class TelloNPEEnv(gym.Env):
    """Reach the goal without hitting anything, seeing only the camera and the goal vector."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, arena: str | Arena = "simple", image_size: int = 84, frame_stack: int = 4,
                 max_steps: int = 200, step_seconds: float = 0.3, max_speed: float = 1.0,
                 altitude: float = DEFAULT_ALTITUDE, distance_scale: float = DEFAULT_DISTANCE_SCALE,
                 randomize_appearance: bool = True, physics_hz: float = 50.0,
                 motion: MotionParams | None = None, apf: APFParams | None = None,
                 teacher_view_deg: float | None = None, teacher_memory: bool = False, frame_spacing: int = 1,
                 teacher_escape: str = "goal", teacher: str = "apf", camera: CameraParams | None = None,
                 randomization: Randomization | None = None,
                 surprise: int = 0, canonical: CameraParams | None = None, reproject: bool = True,
                 render_frames: bool = True, supervised: bool = False, map_obstacles: bool = True,
                 supervised_share: float = 1.0,
                 supervisor: SupervisorConfig | None = None, collision: str = "clearance",
                 goal_input: str = "goal", render_mode: str | None = None, seed: int | None = None):
        self.arena = arena if isinstance(arena, Arena) else load_arena(arena)
        self.image_size, self.frame_stack = image_size, frame_stack
        self.max_steps, self.step_seconds, self.max_speed = max_steps, step_seconds, max_speed
        self.altitude, self.distance_scale = altitude, distance_scale
        # The teacher repels from the obstacles inflated by the collision clearance and
        # slides round them (measured: 95-100% teacher success on simple and complex
        # against 48% for the authors' field; see docs/twin.md). apf=APFParams() restores theirs.
        # teacher_view_deg limits the teacher's repulsion to obstacles within ± that angle of
        # the heading, so that what it reacts to is (mostly) what the camera shows.
        # teacher_memory (with a view limit) makes the teacher repel from the obstacles that were in view
        # at the times of the stacked frames: it knows what the student's observation can know.
        view = None if not teacher_view_deg else math.radians(teacher_view_deg)
        # teacher "routed" pulls at a carrot on the shortest path instead of at the goal (tello_npe.route): the
        # same field without its local minima (a box on the line to the goal, a wall with a door, a cup).
        try:
            check_teacher(teacher, teacher_view_deg, teacher_memory)
        except ValueError as e:
            raise ValueError(f"TelloNPEEnv: {e}") from None
        self.teacher_memory = bool(teacher_memory)
        self.teacher = teacher
        # goal_input "route": the goal vector the policy sees points down the route through the layout's walls
        # (tello_npe.route.WallRoute, as `fly` plans it on the arena file's walls); "goal": at the goal itself
        try:
            check_goal_input(goal_input)
        except ValueError as e:
            raise ValueError(f"TelloNPEEnv: {e}") from None
        self.goal_input = goal_input
        self._wall_route: WallRoute | None = None  # built at each reset for goal_input "route"
        self._route: RouteField | None = None  # the routed teacher's, built at each reset
        self._seen: list[frozenset[int]] = []  # per step: indices of the obstacles in the teacher's view
        # teacher_escape picks which way the teacher slides round an obstacle (apf.escape_sign): "drone"
        # ends its stall in front of a flat face (the lab's first box). Its repulsion gain is the authors' (1)
        # and its swirl one repulsion's worth (tangential gain 1); a stronger, wider field ("wide berth") was
        # measured no better for the students (docs/lab-notes/training-rounds.md) and is apf=APFParams(...) now.
        self.apf_params = apf or APFParams(safety_margin=self.arena.collision_clearance, tangential_gain=1.0,
                                           repulsion_gain=1.0, view_half_angle=view, escape_side=teacher_escape)
        self.render_mode = render_mode
        # The world each episode is flown in (sim/randomize.py): the camera (this one, or drawn around it), the
        # picture, colours, light, video latency, the drone's response and the altitude it holds.
        self.surprise = int(surprise)  # at most this many unmapped boxes per episode (0 to this, drawn)
        # supervised: the flight's supervisor clamps every command (built at each reset from the mapped obstacles),
        # with `supervisor` as a flight.toml's [supervisor] sets it (default: the flight's defaults, the arena's
        # geofence margin, as `fly` loads them); map_obstacles False: an empty map, the speed caps and fence only
        # supervised_share: the share of episodes supervised, drawn per episode from its seed (the rest fly
        # unsupervised, so that a policy trained so meets both the fence's slowed states and its own walls)
        self.supervised, self.map_obstacles = bool(supervised), bool(map_obstacles)
        if not 0.0 <= supervised_share <= 1.0:
            raise ValueError(f"TelloNPEEnv: supervised_share {supervised_share!r} is not between 0 and 1")
        self.supervised_share = float(supervised_share)
        self._share_rng = np.random.default_rng(seed)
        self.supervisor_config = supervisor or SupervisorConfig(geofence_margin=self.arena.geofence_margin)
        self._supervisor: Supervisor | None = None
        # collision "clearance": an episode ends as a collision once the body is within the arena's collision
        # clearance of an obstacle (training's and eval's judgement); "contact": only once it touches, as the
        # twin's crash judges a flight (`tello-npe bench flight success`)
        if collision not in ("clearance", "contact"):
            raise ValueError(f"TelloNPEEnv: collision {collision!r} is neither 'clearance' nor 'contact'")
        self.collision = collision
        self.kept_out_steps = 0  # this episode's steps whose command the keep-out or the geofence changed
        # The policy sees through the canonical camera: frames of any other are re-projected into it.
        self.canonical = canonical or CameraParams()
        self.reproject = reproject  # False: frames as the camera takes them (a policy from before re-projection)
        # False: no frame is rendered and the image observation stays black (for an observation that does not read
        # the camera: sim/ppo_env.py's laser scan); it halves a step's time.
        self.render_frames = bool(render_frames)
        self._view: CanonicalView | None = None
        self.camera = camera or CameraParams()
        self.randomization = randomization or NOMINAL
        self.conditions = Conditions(diagonal_fov_deg=self.camera.diagonal_fov_deg, pitch_deg=self.camera.pitch_deg,
                                     altitude=altitude)
        self._world_rng = np.random.default_rng(seed)
        self.twin = Twin(self.arena, seed=0 if seed is None else seed, motion=motion, physics_hz=physics_hz,
                         randomize_appearance=randomize_appearance, camera=self.camera)
        self._motion = self.twin.motion
        self.frame_spacing = frame_spacing  # steps between stacked frames (see observation.FrameStack)
        self.frames = FrameStack(frame_stack, image_size, frame_spacing)
        self._goal_now = np.zeros(2, np.float32)  # the newest goal features (the observation's goal vector)
        self.observation_space = spaces.Dict({
            "image": spaces.Box(0, 255, (frame_stack * 3, image_size, image_size), np.uint8),
            "goal": spaces.Box(np.array([0.0, -1.0], np.float32), np.array([100.0, 1.0], np.float32),
                               dtype=np.float32),
        })
        self.action_space = spaces.MultiDiscrete([N_LEVELS, N_LEVELS])
        self._last_frame: np.ndarray | None = None

    # ------------------------------------------------------------ helpers

    def _goal(self) -> tuple[float, float]:
        g = self.twin.layout.goal.position
        return goal_vector(self.twin.position[:2], self.twin.yaw, g[:2])

    def _observation(self) -> dict[str, np.ndarray]:
        return {"image": self.frames.stacked(), "goal": self._goal_now.copy()}

    def _goal_features(self) -> np.ndarray:
        """The policy's goal input (`goal_input`), scaled as `tello_npe.observation.goal_features`."""
        if self._wall_route is not None:
            return goal_features(*self._wall_route.goal_vector(self.twin.position[:2], self.twin.yaw),
                                 self.distance_scale)
        return goal_features(*self._goal(), self.distance_scale)

    def teacher_velocity(self) -> np.ndarray:
        """The teacher's continuous body-frame velocity (forward, left) for the current state, m/s."""
        g = self.twin.layout.goal.position
        obstacles, params = self.twin.layout.obstacles, self.apf_params
        if self.teacher == "routed":
            g = self._route.carrot(self.twin.position[:2])
        if self.teacher_memory:
            known = remembered(self._seen, self.frame_stack, self.frame_spacing)
            obstacles = [o for i, o in enumerate(obstacles) if i in known]
            params = dataclasses.replace(params, view_half_angle=None)
        return np.array(apf_velocity(self.twin.position[:2], self.twin.yaw, g[:2], obstacles, params))

    def teacher_action(self, velocity: np.ndarray | None = None) -> np.ndarray:
        """The APF teacher's action for the current state (reads the true layout): its velocity's levels."""
        vx, vy = self.teacher_velocity() if velocity is None else velocity
        return np.array(velocity_levels(vx, vy, self.max_speed), dtype=np.int64)

    def _look(self) -> None:
        """Record which obstacles the teacher's view holds now (for teacher_memory)."""
        if not self.teacher_memory:
            return
        if self._steps == 0:
            self._seen.clear()
        obstacles = self.twin.layout.obstacles
        self._seen.append(in_view(self.twin.position[:2], self.twin.yaw, obstacles, self.apf_params.view_half_angle))

    def _info(self, outcome: str | None) -> dict[str, Any]:
        velocity = self.teacher_velocity()
        info = {"outcome": outcome, "clearance": self._clearance, "distance": self._distance,
                "teacher_action": self.teacher_action(velocity),
                "teacher_velocity": (velocity / self.max_speed).astype(np.float32), "path_length": self._path_length,
                "energy": self._energy, "steps": self._steps, "min_clearance": self._min_clearance,
                "kept_out_steps": self.kept_out_steps}
        return info

    # ------------------------------------------------------------ gym API

    def _draw_conditions(self) -> Conditions:
        r = self.randomization
        c = r.draw(self._world_rng)
        # A range left at the nominal default keeps what this environment was built with (camera, altitude, lag).
        keep = {}
        if r.diagonal_fov_deg == NOMINAL.diagonal_fov_deg:
            keep["diagonal_fov_deg"] = self.camera.diagonal_fov_deg
        if r.pitch_deg == NOMINAL.pitch_deg:
            keep["pitch_deg"] = self.camera.pitch_deg
        if r.altitude == NOMINAL.altitude:
            keep["altitude"] = self.altitude
        if r.tau_horizontal == NOMINAL.tau_horizontal:
            keep["tau_horizontal"] = self._motion.tau_horizontal
        return dataclasses.replace(c, **keep)

    def _apply_conditions(self) -> None:
        c = self.conditions
        if (c.diagonal_fov_deg, c.pitch_deg) != (self.twin.camera.diagonal_fov_deg, self.twin.camera.pitch_deg):
            self.twin.set_camera(self.camera.with_fov(c.diagonal_fov_deg, c.pitch_deg))
        if c.tau_horizontal != self.twin.motion.tau_horizontal:
            self.twin.motion = dataclasses.replace(self._motion, tau_horizontal=c.tau_horizontal)
        light = light_direction(c) if self.randomization.light else None
        if c.palette in ("arena", "muted", "vivid"):  # jitter is the twin's own (randomize_appearance)
            a = self.arena
            floor, wall, colors = palette_colors(c, a.floor_color, a.wall_color,
                                                 [o.color or a.obstacle_color for o in self.twin.layout.obstacles])
            self.twin.paint(floor, wall, colors, light)
        elif light is not None:
            self.twin.paint(light=light)

    def _picture(self) -> np.ndarray:
        """The observation's frame: rendered by the episode's camera, re-projected into the canonical one (with
        the camera as a calibration would believe it) when they differ, then the picture's conditions."""
        if not self.render_frames:
            return np.zeros((self.image_size, self.image_size, 3), np.uint8)
        if self._view is None:
            frame = self.twin.render(self.image_size, self.image_size)
        else:  # rendered at twice the size, so that the re-projection has detail to spare
            big = self.twin.render(2 * self.image_size, 2 * self.image_size)
            frame = preprocess_frame(big, self.image_size, self._view).transpose(1, 2, 0)
        return apply_picture(np.ascontiguousarray(frame), self.conditions, self._world_rng)

    def _make_view(self) -> None:
        c, cam = self.conditions, self.twin.camera
        believed = cam.with_fov(cam.diagonal_fov_deg + c.calibration_error[0], cam.pitch_deg + c.calibration_error[1])
        self._view = None if not self.reproject or (same_view(cam, self.canonical) and same_view(believed, cam)) \
            else CanonicalView(believed, self.canonical, self.image_size)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.twin.rng = np.random.default_rng(seed)
            self._world_rng = np.random.default_rng((seed, 0x5EED))
        self.conditions = self._draw_conditions()
        self.altitude = self.conditions.altitude
        layout = (options or {}).get("layout")
        if layout is None and self.surprise:
            # Up to `surprise` boxes the arena does not have, mostly in the way (sim/surprise.py): the policy
            # must see obstacles, not remember where a room's boxes stand.
            layout = self.arena.sample_layout(self.twin.rng, None, self.altitude)
            count = int(self._world_rng.integers(0, self.surprise + 1))
            for k in range(count, 0, -1):  # as many as fit
                try:
                    layout = surprise_layout(self.arena, layout, k, int(self._world_rng.integers(2**31)),
                                             altitude=self.altitude)[0]
                    break
                except ValueError:
                    continue
        self.twin.reset(layout=layout, flying=True, altitude=self.altitude)
        if seed is not None:
            self._share_rng = np.random.default_rng((seed, 0xFE7CE))
        self._supervisor = None
        if self.supervised and self._share_rng.random() < self.supervised_share:  # a share of 1: every episode
            # what `fly` hands its supervisor: the arena file's obstacles, the surprises left out
            a, config = self.arena, self.supervisor_config
            self._supervisor = Supervisor(config, Geofence.from_bounds(a.bounds_min, a.bounds_max,
                                                                       config.geofence_margin),
                                          obstacles=[o for o in self.twin.layout.obstacles
                                                     if self.map_obstacles
                                                     and getattr(o, "kind", None) != "surprise"],
                                          body_radius=self.twin.motion.body_radius,
                                          hold_horizon=rc_hold_seconds(config.link_outage))
        self.kept_out_steps = 0
        if self.teacher == "routed":  # once per layout: 10-140 ms, a few steps' time
            self._route = RouteField.build(self.arena, self.twin.layout, self.altitude)
        self._wall_route = None
        if self.goal_input == "route":  # the walls a lab maps, the surprises and furniture left out
            a, layout = self.arena, self.twin.layout
            self._wall_route = WallRoute.plan(a.bounds_min, a.bounds_max, a.collision_clearance,
                                              mapped_walls(layout.obstacles), layout.goal.position[:2],
                                              layout.goal.radius, self.altitude)
        self._apply_conditions()
        self._make_view()
        self._steps, self._path_length, self._energy = 0, 0.0, 0.0
        self._distance = self._goal()[0]
        self._clearance = self.twin.clearance()
        self._min_clearance = self._clearance
        self._last_frame = self._picture()
        self.frames.reset(self._last_frame)
        self._goal_now = np.asarray(self._goal_features(), np.float32)
        self._look()
        return self._observation(), self._info(None)

    def _command(self, forward: int, lateral: int) -> tuple[float, float, float, float]:
        """The body velocity (vx, vy, vz, yaw rate) an action asks for at the current pose: the levels, and the
        altitude and heading held as the flight holds them (the twin's lag does the rest)."""
        return body_command(int(forward), int(lateral), float(self.twin.position[2]), self.twin.yaw,
                            altitude=self.altitude, heading=self.twin.layout.start_yaw, max_speed=self.max_speed)

    def step(self, action):
        before = self.twin.position.copy()
        vx, vy, vz, yaw_rate = self._command(action[0], action[1])
        # Video latency: the frame this step ends with was taken `latency` before the step's end.
        latency = min(self.conditions.latency_s, self.step_seconds)
        kept_out = False
        if self.step_seconds - latency > 1e-9:
            kept_out = self._fly((vx, vy, vz, yaw_rate), self.step_seconds - latency)
        if latency > 0:
            frame = self._picture()
            kept_out = self._fly((vx, vy, vz, yaw_rate), latency) or kept_out
        self.kept_out_steps += kept_out
        self._steps += 1
        after = self.twin.position
        self._path_length += float(np.linalg.norm(after - before))
        self._energy += (vx * vx + vy * vy + vz * vz) * self.step_seconds

        previous = self._distance
        self._distance = self._goal()[0]
        self._clearance = self.twin.clearance()
        self._min_clearance = min(self._min_clearance, self._clearance)
        reward = 0.1 * (previous - self._distance) - 0.002
        outcome = None
        state = self.twin.state
        if self._distance < self.twin.layout.goal.radius:
            outcome, reward = "success", reward + 10.0
        elif self._clearance < self._collision_clearance() or \
                (state.crashed and state.crash_reason == "hit an obstacle"):
            outcome, reward = "collision", reward - 1.0
        elif self.twin.distance_to_bounds() < 0.0 or state.crashed:
            outcome, reward = "out_of_bounds", reward - 1.0
        terminated = outcome is not None
        truncated = not terminated and self._steps >= self.max_steps
        if truncated:
            outcome = "timeout"
        self._last_frame = frame if latency > 0 else self._picture()
        self.frames.push(self._last_frame)
        self._goal_now = np.asarray(self._goal_features(), np.float32)
        self._look()
        info = self._info(outcome)
        if outcome in ("collision", "out_of_bounds"):
            info["hit"] = self.hit_report(wall=outcome == "out_of_bounds")
        return self._observation(), reward, terminated, truncated, info

    def _collision_clearance(self) -> float:
        """m of clearance (surface to the body) below which a step ends as a collision."""
        return 0.0 if self.collision == "contact" else self.arena.collision_clearance - self.twin.motion.body_radius

    def hit_report(self, wall: bool = False) -> dict[str, Any]:
        """What the drone hit, as it hit it: the bearing from the nose (deg, CCW positive) of the nearest
        obstacle, or with `wall` of the nearest wall of the room; whether that lay inside the episode's camera's
        horizontal field of view; and whether it was a wall, one of the arena's obstacles or a surprise box."""
        x, y = float(self.twin.position[0]), float(self.twin.position[1])
        if wall:  # the nearest of the four walls, straight out through it
            lo, hi = self.arena.bounds_min, self.arena.bounds_max
            gaps = {(-1.0, 0.0): x - lo[0], (1.0, 0.0): hi[0] - x, (0.0, -1.0): y - lo[1], (0.0, 1.0): hi[1] - y}
            wx, wy = min(gaps, key=gaps.get)
            bx, by = world_to_body(wx, wy, self.twin.yaw)
            bearing, kind = math.atan2(by, bx), "wall"
        else:
            obstacle, bearing, _ = bearing_of_nearest(self.twin.position, self.twin.yaw, self.twin.layout.obstacles)
            kind = "surprise" if getattr(obstacle, "kind", None) == "surprise" else "obstacle"
        camera = self.twin.camera  # the episode's camera (`_apply_conditions`)
        degrees = math.degrees(bearing)
        return {"bearing_deg": round(degrees, 1), "in_view": camera.sees_bearing(degrees),
                "half_view_deg": round(camera.horizontal_fov_deg / 2.0, 1), "what": kind}

    def _fly(self, velocity, seconds: float) -> bool:
        """Fly the commanded body velocity for `seconds`: through the supervisor's clamp, re-applied every
        SUPERVISOR_TICK_S at the new pose, when supervised. The drone moves rc_scale times what it is told.
        Returns whether the supervisor's keep-out or geofence changed the command."""
        k = self.conditions.rc_scale  # the drone's real speed per command
        chunks = 1 if self._supervisor is None else max(1, math.ceil(seconds / SUPERVISOR_TICK_S - 1e-9))
        changed = False
        for _ in range(chunks):
            vx, vy, vz, yaw_rate = velocity
            if self._supervisor is not None:
                command = self._supervisor.clamped_command(self.twin.position, self.twin.yaw, velocity, steer=True)
                vx, vy, vz, yaw_rate = command.velocity
                changed = changed or command.kept_out or command.fenced
            self.twin.set_velocity_target(k * vx, k * vy, k * vz, yaw_rate)
            self.twin.step(seconds / chunks)
        return changed

    def supervisor_speeds(self, forward: int, lateral: int) -> tuple[float, float, bool]:
        """This action's (asked, let through) horizontal speed under the flight's supervisor at the current pose,
        and whether an obstacle cut it (the same speed twice, False, when not supervised): the shield's question
        (tello_npe.flight.shield), asked as `fly` asks it."""
        command = self._command(forward, lateral)
        if self._supervisor is None:
            speed = math.hypot(command[0], command[1])
            return speed, speed, False
        return speeds_under(self._supervisor, self.twin.position, self.twin.yaw, command, steer=True)

    def render(self):
        return self._last_frame

    def close(self):
        self.twin.close()


def _register() -> None:
    for name in ("simple", "complex", "lab"):
        env_id = f"TelloNPE-{name.capitalize()}-v0"
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="sim.envs:TelloNPEEnv", kwargs={"arena": name})


_register()
