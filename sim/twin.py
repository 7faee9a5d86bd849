"""The PyBullet twin of the lab: an arena's room and obstacles, and a Tello.

PyBullet (DIRECT mode, TinyRenderer) gives the camera its picture and an
independent collision query for the tests. The drone itself is not a rigid
body under forces: a Tello takes velocity commands, so it is modelled as
body-velocity targets reached with a first-order lag (DESIGN.md), integrated
exactly at the physics rate. Collisions and clearance are analytic
(`geometry.ObstacleField`), checked at every physics sub-step.

A reset moves bodies; the world (floor, walls, goal, drone) is built once.
Obstacles of the same shape and size are reused across layouts; only
obstacles whose size changes (the `complex` arena's random furniture) are
replaced, one body each.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import pybullet as p

from tello_npe.actions import RcScale, rc_to_velocity
from tello_npe.arena import DEFAULT_ALTITUDE, Arena, Layout
from tello_npe.camera import CameraParams
from tello_npe.geometry import ObstacleField, body_to_world, distance_to_bounds, quaternion_from_yaw, wrap_angle

GRAVITY = 9.81


@dataclass(frozen=True)
class MotionParams:
    """The Tello motion model. Defaults and where they come from:

    - time constants: a Tello reaches a new rc velocity in roughly 0.5-1 s
      (about three time constants); 0.25 s horizontal/vertical and 0.15 s yaw
      are estimates from published flight videos and logs, not a fit to our
      drone. Measure yours with a step in rc and `tello-npe replay`.
    - limits: Tello normal mode, about 4 m/s horizontal (100 rc units at the
      paper's 0.04 m/s per unit), 1 m/s vertical, 100 deg/s yaw.
    - takeoff climbs to about 1 m (the SDK's takeoff height, 0.8-1.2 m in
      practice) at 0.6 m/s; landing descends at 0.5 m/s.
    - battery: about 13 minutes of hover from 100% (DJI's figure), so
      100 / (13 * 60) % per second flying; 0.005 %/s idle.
    """

    tau_horizontal: float = 0.25  # s
    tau_vertical: float = 0.25  # s
    tau_yaw: float = 0.15  # s
    max_horizontal_speed: float = 4.0  # m/s
    max_vertical_speed: float = 1.0  # m/s
    max_yaw_rate: float = math.radians(100.0)  # rad/s
    takeoff_height: float = 1.0  # m
    takeoff_speed: float = 0.6  # m/s
    landing_speed: float = 0.5  # m/s
    battery_drain_flying: float = 100.0 / (13 * 60)  # %/s
    battery_drain_idle: float = 0.005  # %/s
    body_radius: float = 0.1  # m: a Tello is 98 x 92 mm without guards; contact below this is a crash
    tilt_per_acceleration: float = math.radians(2.5)  # rad per m/s^2: the attitude the state stream shows
    velocity_noise: float = 0.0  # m/s, std of a random gust added per physics step (seeded)
    rc_scale: RcScale = field(default_factory=RcScale)

    def varied(self, drone) -> "MotionParams":
        """These parameters with a fault profile's `[drone]` overrides (`sim.faults.DroneVariation`)."""
        o = drone.overrides()
        scale = {k: o[k] for k in ("speed_per_unit", "vertical_per_unit") if k in o}
        if "yaw_rate_per_unit_deg" in o:
            scale["yaw_rate_per_unit"] = math.radians(o["yaw_rate_per_unit_deg"])
        rest = {k: o[k] for k in ("tau_horizontal",) if k in o}
        return replace(self, rc_scale=replace(self.rc_scale, **scale), **rest)


@dataclass
class DroneState:
    position: np.ndarray  # world, m
    velocity_world: np.ndarray  # m/s
    yaw: float  # rad, CCW from world x
    yaw_rate: float
    roll: float
    pitch: float
    acceleration_world: np.ndarray
    phase: str  # "landed", "taking_off", "flying", "landing", "falling", "crashed"
    battery: float  # percent
    flight_time: float  # s with motors on
    crashed: bool
    crash_reason: str | None

    @property
    def flying(self) -> bool:
        return self.phase in ("taking_off", "flying", "landing")

    @property
    def velocity_body(self) -> tuple[float, float, float]:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        vx, vy, vz = self.velocity_world
        return c * vx + s * vy, -s * vx + c * vy, vz


class Twin:
    """An arena's room in PyBullet with one simulated Tello."""

    DRONE_NAME = "tello1"

    def __init__(self, arena: Arena, seed: int = 0, motion: MotionParams | None = None,
                 physics_hz: float = 100.0, camera: CameraParams | None = None,
                 randomize_appearance: bool = False):
        self.arena = arena
        self.motion = motion or MotionParams()
        self.camera = camera or CameraParams()
        self.physics_dt = 1.0 / physics_hz
        self.randomize_appearance = randomize_appearance
        self.rng = np.random.default_rng(seed)
        self.time = 0.0
        self.light = self.LIGHT / np.linalg.norm(self.LIGHT)  # towards the scene's light; paint() moves it
        self._body_light: dict = {}
        self._client = p.connect(p.DIRECT)
        self._pool: dict[tuple, list[int]] = {}  # shape key -> parked body ids
        self._obstacle_bodies: list[tuple[tuple, int]] = []
        self._build_world()
        self.set_camera(self.camera)
        self.layout: Layout | None = None
        self.reset()

    def set_camera(self, camera: CameraParams) -> None:
        """Render with this camera from now on (field of view, aspect, pitch; a reset keeps it)."""
        self.camera = camera
        self._projection = p.computeProjectionMatrixFOV(
            camera.vertical_fov_deg, camera.aspect, camera.near, camera.far, physicsClientId=self._client)
        self.__dict__.pop("_ray_cache", None)

    # ------------------------------------------------------------ world

    def _build_world(self) -> None:
        # The room's shell (floor, walls) is not a PyBullet body: it is ray-cast
        # analytically in `render` (a face of a box room is a plane), which is
        # exact and costs a fraction of rasterising half the screen in TinyRenderer.
        c = self._client
        self._shell_table = self._default_shell_colors()
        goal = self.arena.goal()
        gv = p.createVisualShape(p.GEOM_BOX, halfExtents=[s / 2 for s in goal.size],
                                 rgbaColor=[1.0, 0.45, 0.0, 1], physicsClientId=c)
        self._goal_body = p.createMultiBody(0, -1, gv, [0, 0, 0], physicsClientId=c)
        # The goal's marking: a dark band around the box, as on the lab's goal box.
        mark = p.createVisualShape(p.GEOM_BOX, halfExtents=[goal.size[0] / 2 + 0.005, goal.size[1] / 2 + 0.005,
                                                            goal.size[2] / 8],
                                   rgbaColor=[0.1, 0.1, 0.1, 1], physicsClientId=c)
        self._goal_mark = p.createMultiBody(0, -1, mark, [0, 0, 0], physicsClientId=c)
        col = p.createCollisionShape(p.GEOM_SPHERE, radius=self.motion.body_radius, physicsClientId=c)
        self._drone_body = p.createMultiBody(0.08, col, -1, [0, 0, 1], physicsClientId=c)

    def _shape_key(self, o) -> tuple:
        if o.shape == "cylinder":
            return ("cylinder", round(o.radius, 4), round(o.height, 4), o.color)
        return ("box", *(round(s, 4) for s in o.size), o.color)

    def _make_body(self, key: tuple, o) -> int:
        c = self._client
        color = [*(o.color or self.arena.obstacle_color), 1]
        if o.shape == "cylinder":
            col = p.createCollisionShape(p.GEOM_CYLINDER, radius=o.radius, height=o.height, physicsClientId=c)
            vis = p.createVisualShape(p.GEOM_CYLINDER, radius=o.radius, length=o.height, rgbaColor=color,
                                      physicsClientId=c)
        else:
            ext = [s / 2 for s in o.size]
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=ext, physicsClientId=c)
            vis = p.createVisualShape(p.GEOM_BOX, halfExtents=ext, rgbaColor=color, physicsClientId=c)
        return p.createMultiBody(0, col, vis, [0, 0, -50], physicsClientId=c)

    def _place_obstacles(self, obstacles) -> None:
        c = self._client
        for key, body in self._obstacle_bodies:  # park everything, then take what is needed
            self._pool.setdefault(key, []).append(body)
        self._obstacle_bodies = []
        for o in obstacles:
            key = self._shape_key(o)
            parked = self._pool.get(key)
            body = parked.pop() if parked else self._make_body(key, o)
            p.resetBasePositionAndOrientation(body, [o.x, o.y, o.height / 2],
                                              quaternion_from_yaw(getattr(o, "yaw", 0.0)), physicsClientId=c)
            self._obstacle_bodies.append((key, body))
        # Bodies no layout used this time: drop sizes that will not recur, park the rest out of sight.
        for key, bodies in self._pool.items():
            for body in bodies:
                p.resetBasePositionAndOrientation(body, [0, 0, -50], [0, 0, 0, 1], physicsClientId=c)
        for key in [k for k, v in self._pool.items() if k[0] == "box" and len(self._pool) > 64]:
            for body in self._pool.pop(key):
                p.removeBody(body, physicsClientId=c)
        if self.randomize_appearance:
            self._randomize_colors()

    def paint(self, floor=None, wall=None, obstacle_colors=None, light=None) -> None:
        """Recolour this layout's room and obstacles (RGB 0..1; one colour per obstacle, in layout order) and
        move the light (a vector towards it); None keeps each as it is. Colours last until the next reset."""
        if light is not None:
            self.light = np.asarray(light, dtype=float) / np.linalg.norm(light)
            self._body_light = {"lightDirection": self.light.tolist()}  # TinyRenderer's own default otherwise
        base_floor, base_wall = self._shell_base
        self._shell_table = self._default_shell_colors(base_floor if floor is None else floor,
                                                        base_wall if wall is None else wall)
        for (key, body), color in zip(self._obstacle_bodies, obstacle_colors or ()):
            p.changeVisualShape(body, -1, rgbaColor=[*color, 1], physicsClientId=self._client)

    def _randomize_colors(self) -> None:
        c, rng = self._client, self.rng

        def jitter(base, amount=0.15):
            return [*np.clip(np.asarray(base) * rng.uniform(0.75, 1.25) + rng.uniform(-amount, amount, 3), 0, 1), 1]

        self._shell_table = self._default_shell_colors(jitter(self.arena.floor_color)[:3],
                                                        jitter(self.arena.wall_color)[:3])
        for (key, body), o in zip(self._obstacle_bodies, self.layout.obstacles):
            p.changeVisualShape(body, -1, rgbaColor=jitter(o.color or self.arena.obstacle_color),
                                physicsClientId=c)

    # ------------------------------------------------------------ episodes

    def reset(self, seed: int | None = None, goal: str | None = None, layout: Layout | None = None,
              flying: bool = False, altitude: float = DEFAULT_ALTITUDE) -> Layout:
        """New layout (drawn from the arena, or the one given); drone at the start.

        `flying=True` starts the drone hovering at `altitude` (training);
        otherwise it stands on the floor, motors off, as on the lab floor.
        """
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.layout = layout or self.arena.sample_layout(self.rng, goal, altitude)
        self.field = ObstacleField(self.layout.obstacles)
        self._place_obstacles(self.layout.obstacles)
        g = self.layout.goal
        gz = g.position[2]
        p.resetBasePositionAndOrientation(self._goal_body, [g.position[0], g.position[1], gz], [0, 0, 0, 1],
                                          physicsClientId=self._client)
        p.resetBasePositionAndOrientation(self._goal_mark, [g.position[0], g.position[1], gz], [0, 0, 0, 1],
                                          physicsClientId=self._client)
        sx, sy = self.layout.start_xy
        self._pos = np.array([sx, sy, altitude if flying else 0.0])
        self._vel = np.zeros(3)
        self._acc = np.zeros(3)
        self._yaw = self.layout.start_yaw
        self._yaw_rate = 0.0
        self._target = np.zeros(4)  # vx body, vy body, vz, yaw rate
        self._phase = "flying" if flying else "landed"
        self._battery = 100.0
        self._flight_time = 0.0
        self._crash_reason: str | None = None
        self._sync_drone_body()
        return self.layout

    # ------------------------------------------------------------ drone interface

    def set_rc(self, a: int, b: int, c: int, d: int) -> None:
        """Tello rc semantics: a right, b forward, c up, d yaw clockwise; -100..100."""
        self.set_velocity_target(*rc_to_velocity(a, b, c, d, self.motion.rc_scale))

    def set_velocity_target(self, vx_body: float, vy_body: float, vz: float, yaw_rate: float) -> None:
        m = self.motion
        h = math.hypot(vx_body, vy_body)
        if h > m.max_horizontal_speed:
            vx_body, vy_body = vx_body * m.max_horizontal_speed / h, vy_body * m.max_horizontal_speed / h
        self._target[:] = (vx_body, vy_body, float(np.clip(vz, -m.max_vertical_speed, m.max_vertical_speed)),
                           float(np.clip(yaw_rate, -m.max_yaw_rate, m.max_yaw_rate)))

    def takeoff(self) -> bool:
        if self._phase != "landed" or self._battery <= 0:
            return False
        self._phase = "taking_off"
        self._target[:] = 0
        return True

    def land(self) -> bool:
        if self._phase not in ("flying", "taking_off"):
            return False
        self._phase = "landing"
        self._target[:] = 0
        return True

    def emergency(self) -> None:
        """Motors off wherever it is: it falls."""
        if self._phase in ("taking_off", "flying", "landing"):
            self._phase = "falling"
        self._target[:] = 0

    def battery_sag(self, percent: float) -> None:
        """Drop the battery by `percent` (fault injection)."""
        self._battery = max(0.0, self._battery - percent)

    # ------------------------------------------------------------ physics

    def step(self, dt: float) -> None:
        """Advance the twin by dt seconds in equal physics sub-steps of at most `physics_dt`.

        Contact is checked on every sub-step's position at once (vectorised);
        on a contact the drone is put back where it touched and falls from
        there for the rest of the step.
        """
        n = max(1, int(math.ceil(dt / self.physics_dt - 1e-9)))
        h = dt / n
        airborne = self._phase in ("flying", "taking_off", "landing")
        positions = np.empty((n, 3))
        for i in range(n):
            self._substep(h)
            positions[i] = self._pos
        if airborne:
            k = self._first_contact(positions)
            if k is not None:
                self._pos = positions[k].copy()
                self._vel[:2] = 0.0  # a Tello that touches something stops and tumbles down
                self._phase = "falling"
                for _ in range(n - k - 1):
                    self._substep(h)
        self.time += dt
        self._sync_drone_body()

    def _substep(self, h: float) -> None:
        m = self.motion
        phase = self._phase
        if phase in ("landed", "crashed"):
            self._vel[:] = 0
            self._acc[:] = 0
            self._yaw_rate = 0.0
            self._battery = max(0.0, self._battery - m.battery_drain_idle * h)
            return
        old_vel = self._vel.copy()
        if phase == "falling":
            self._vel[2] -= GRAVITY * h
            self._vel[:2] *= math.exp(-h / 1.0)  # drag
        else:
            tx, ty, tz, tyaw = self._target
            if phase == "taking_off":
                tx = ty = tyaw = 0.0
                # Climb, then settle on the takeoff height without overshoot.
                tz = min(m.takeoff_speed, 2.0 * (m.takeoff_height - self._pos[2]))
                if abs(self._pos[2] - m.takeoff_height) < 0.02 and abs(self._vel[2]) < 0.05:
                    self._phase = "flying"
            elif phase == "landing":
                tx = ty = tyaw = 0.0
                tz = -m.landing_speed
            wx, wy = body_to_world(tx, ty, self._yaw)
            kh, kv, ky = (1 - math.exp(-h / m.tau_horizontal), 1 - math.exp(-h / m.tau_vertical),
                          1 - math.exp(-h / m.tau_yaw))
            self._vel[0] += (wx - self._vel[0]) * kh
            self._vel[1] += (wy - self._vel[1]) * kh
            self._vel[2] += (tz - self._vel[2]) * kv
            self._yaw_rate += (tyaw - self._yaw_rate) * ky
            if m.velocity_noise:
                self._vel[:2] += self.rng.normal(0.0, m.velocity_noise, 2) * math.sqrt(h)
            self._flight_time += h
            self._battery = max(0.0, self._battery - m.battery_drain_flying * h)
            if self._battery <= 0.0 and self._phase == "flying":
                self._phase = "landing"  # the Tello lands itself on an empty battery
        self._pos += self._vel * h
        self._yaw = wrap_angle(self._yaw + self._yaw_rate * h)
        self._acc = (self._vel - old_vel) / h
        if self._pos[2] <= 0.0 and self._phase in ("landing", "falling"):
            self._pos[2] = 0.0
            self._vel[:] = 0
            self._phase = "landed" if self._phase == "landing" else "crashed"
            if self._phase == "crashed":
                self._crash_reason = self._crash_reason or "fell (motors stopped)"

    def _first_contact(self, positions: np.ndarray) -> int | None:
        """Index of the first sub-step position touching an obstacle or the room; sets the reason."""
        r = self.motion.body_radius
        lo, hi = self.arena.bounds_min, self.arena.bounds_max
        out = np.any((positions[:, :2] < lo[:2] + r) | (positions[:, :2] > hi[:2] - r), axis=1) | \
            (positions[:, 2] > hi[2] - r)
        hit = self.field.clearance(positions, r) < 0.0
        touching = np.flatnonzero(hit | out)
        if not len(touching):
            return None
        k = int(touching[0])
        self._crash_reason = "hit an obstacle" if hit[k] else "hit the room's boundary"
        return k

    def _sync_drone_body(self) -> None:
        p.resetBasePositionAndOrientation(self._drone_body, self._pos.tolist(), quaternion_from_yaw(self._yaw),
                                          physicsClientId=self._client)

    # ------------------------------------------------------------ sensing

    @property
    def state(self) -> DroneState:
        m = self.motion
        c, s = math.cos(self._yaw), math.sin(self._yaw)
        ax, ay = c * self._acc[0] + s * self._acc[1], -s * self._acc[0] + c * self._acc[1]
        return DroneState(
            position=self._pos.copy(), velocity_world=self._vel.copy(), yaw=self._yaw, yaw_rate=self._yaw_rate,
            pitch=-m.tilt_per_acceleration * ax if self._phase != "landed" else 0.0,
            roll=m.tilt_per_acceleration * -ay if self._phase != "landed" else 0.0,
            acceleration_world=self._acc.copy(), phase=self._phase, battery=self._battery,
            flight_time=self._flight_time, crashed=self._phase in ("crashed", "falling") and
            self._crash_reason is not None, crash_reason=self._crash_reason)

    @property
    def position(self) -> np.ndarray:
        return self._pos

    @property
    def yaw(self) -> float:
        return self._yaw

    def clearance(self, point=None) -> float:
        """Exact distance from the drone's body (sphere) to the nearest obstacle."""
        point = self._pos if point is None else point
        return float(self.field.clearance(point, self.motion.body_radius)[0])

    def distance_to_bounds(self, point=None) -> float:
        point = self._pos if point is None else point
        return distance_to_bounds(point, self.arena.bounds_min, self.arena.bounds_max)

    SKY = (0.92, 0.94, 0.96)  # above the walls: the lab's ceiling lights, a hall's roof
    LIGHT = np.array([0.4, 0.3, 0.87])  # direction towards the light, for the shell's flat shading

    def _default_shell_colors(self, floor=None, wall=None) -> np.ndarray:
        """RGB 0..255 per shell face: x walls, y walls, floor, sky (flat-shaded by the face normal)."""
        floor = np.asarray(self.arena.floor_color if floor is None else floor, dtype=float)
        wall = np.asarray(self.arena.wall_color if wall is None else wall, dtype=float)
        self._shell_base = (floor, wall)
        shade = lambda n: 0.65 + 0.35 * max(0.0, float(np.dot(n, self.light)))  # noqa: E731
        floor = floor * shade([0, 0, 1])
        faces = [wall * shade([1, 0, 0]), wall * shade([0, 1, 0]), floor, np.asarray(self.SKY), floor * 0.9]
        return np.clip(np.array(faces) * 255.0, 0, 255).astype(np.uint8)

    def _ray_grid(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """Per pixel, the right and up coefficients of its ray (forward coefficient 1), cached."""
        key = (width, height)
        cache = self.__dict__.setdefault("_ray_cache", {})
        if key not in cache:
            tan_v = math.tan(math.radians(self.camera.vertical_fov_deg) / 2)
            cols = (2 * (np.arange(width) + 0.5) / width - 1) * tan_v * self.camera.aspect
            rows = (1 - 2 * (np.arange(height) + 0.5) / height) * tan_v
            cache[key] = [g.astype(np.float32) for g in np.meshgrid(cols, rows)]
        return cache[key]

    def _camera_frame(self):
        c, s = math.cos(self._yaw), math.sin(self._yaw)
        f = self.camera.forward_offset
        eye = np.array([self._pos[0] + c * f, self._pos[1] + s * f, max(self._pos[2], 0.05)])
        pitch = math.radians(self.camera.pitch_deg)
        cp, sp = math.cos(pitch), math.sin(pitch)
        forward = np.array([c * cp, s * cp, sp])
        right = np.array([s, -c, 0.0])
        up = np.array([-c * sp, -s * sp, cp])
        return eye, forward, right, up

    def _render_shell(self, width: int, height: int, eye, forward, right, up) -> tuple[np.ndarray, np.ndarray]:
        """Ray-cast the room's box from inside: colour and eye-space depth per pixel.

        With the camera level (pitch 0, as on the Tello) a ray's horizontal
        direction depends only on its column and its vertical one only on its
        row, so the wall hits are computed per column and the floor/top hits
        per row, then combined by broadcasting.
        """
        kx, ky = self._ray_grid(width, height)
        lo, hi = self.arena.bounds_min.tolist(), self.arena.bounds_max.tolist()
        eye, forward, right, up = eye.tolist(), forward.tolist(), right.tolist(), up.tolist()
        level = abs(forward[2]) < 1e-12
        if level:  # up is (0, 0, 1) and right is horizontal
            kx, ky = kx[:1, :], ky[:, :1]  # (1, W) and (H, 1)
            d = [forward[0] + kx * right[0], forward[1] + kx * right[1], ky * up[2]]
        else:
            d = [forward[i] + kx * right[i] + ky * up[i] for i in range(3)]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = [np.where(d[i] > 0, (hi[i] - eye[i]) / d[i], np.where(d[i] < 0, (lo[i] - eye[i]) / d[i], np.inf))
                 for i in range(3)]
        t_xy = np.minimum(t[0], t[1])
        depth = np.minimum(t_xy, t[2])
        # face: 0 x wall, 1 y wall, 2 floor, 3 sky (leaving through the top), 4 floor's dark tiles
        wall_face = np.where(t[0] <= t[1], 0, 1).astype(np.int8)
        vertical_face = np.where(d[2] < 0, 2, 3).astype(np.int8)
        face = np.where(t[2] < t_xy, vertical_face, wall_face)
        # 1 m floor tiles, faintly marked: real floors have texture, and it gives motion cues.
        hx = eye[0] + depth * d[0]
        hy = eye[1] + depth * d[1]
        dark_tile = (np.floor(hx).astype(np.int32) + np.floor(hy).astype(np.int32)) & 1
        face += (face == 2) * dark_tile.astype(np.int8) * 2  # floor (2) -> dark floor (4)
        return self._shell_table[face], np.broadcast_to(depth, face.shape)

    def render(self, width: int, height: int) -> np.ndarray:
        """The forward camera's RGB picture, (height, width, 3) uint8.

        Obstacles and the goal are rasterised by PyBullet's TinyRenderer; the
        room's shell is ray-cast here; the two are composited by depth.
        """
        eye, forward, right, up = self._camera_frame()
        view = p.computeViewMatrix(eye.tolist(), (eye + forward).tolist(), up.tolist(), physicsClientId=self._client)
        _, _, rgba, depth_buffer, _ = p.getCameraImage(
            width, height, view, self._projection, renderer=p.ER_TINY_RENDERER,
            flags=p.ER_NO_SEGMENTATION_MASK, shadow=0, physicsClientId=self._client, **self._body_light)
        rgba = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)
        depth_buffer = np.asarray(depth_buffer, dtype=np.float32).reshape(height, width)
        shell_rgb, shell_depth = self._render_shell(width, height, eye, forward, right, up)
        near, far = self.camera.near, self.camera.far
        body_depth = far * near / (far - (far - near) * depth_buffer)
        body = (depth_buffer < 1.0) & (body_depth < shell_depth)
        out = shell_rgb
        out[body] = rgba[body, :3]
        return out

    def rigid_body_poses(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """What Motive would track: the drone and the goal, world z-up, quaternions xyzw."""
        goal = self.layout.goal
        return {
            self.DRONE_NAME: (self._pos.copy(), np.array(quaternion_from_yaw(self._yaw))),
            goal.name: (np.array(goal.position, dtype=float), np.array([0.0, 0.0, 0.0, 1.0])),
        }

    def closest_points_distance(self) -> float:
        """PyBullet's own closest-point distance from the drone body to any obstacle (for tests)."""
        best = math.inf
        for _, body in self._obstacle_bodies:
            pts = p.getClosestPoints(self._drone_body, body, 100.0, physicsClientId=self._client)
            if pts:
                best = min(best, min(pt[8] for pt in pts))
        return best

    def close(self) -> None:
        if self._client is not None and p.isConnected(self._client):
            p.disconnect(self._client)
        self._client = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass
