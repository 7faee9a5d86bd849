"""The search-and-rescue PPO seed's task in the twin: its observations and its three rewards (REFERENCE.md §2).

The seed (../shared/seeds/001_817c9175328ab1d9.txt, "Search and Rescue Drone using Reinforcement Learning")
trains PPO on a drone whose state is "laser scan data to measure distances to obstacles, drone odometry to
monitor its position and velocity, and the computed distance to the target" (§5.3), with three reward designs
(§5.4). `PPOEnv` flies `sim.envs.TelloNPEEnv` (its physics, layouts, actions, outcomes and time limit are
unchanged) and replaces its observation and reward; TelloNPEEnv itself is left as it is.

Actions: TelloNPEEnv's, MultiDiscrete([5, 5]) = (forward level, lateral level), 25 actions, heading held.

Observations (`observation`):

- `laser`: a flat float32 vector [scan, odometry, target]:
  - scan: `laser.rays` ranges / `laser.max_range` in [0, 1] (sim/laser.py: a horizontal scan at the drone's
    altitude against the layout's cylinders and turned boxes and the arena's bounds, right to left over
    `laser.fov_deg`; optional Gaussian noise and dropout);
  - odometry ("position and velocity"), 7 numbers: the position in the arena's bounds mapped to [-1, 1]
    (x, then y), cos and sin of the yaw, the body-frame velocity (forward, left) / max_speed, the yaw rate / pi
    rad/s;
  - target ("distance to the target", and its bearing: "the relative location of the target", §5.3):
    [distance / distance_scale, bearing / pi] (tello_npe.observation.goal_features, as the camera policy gets).
  No camera frame is rendered (TelloNPEEnv(render_frames=False)).
- `camera`: TelloNPEEnv's own {"image": stacked frames, "goal": [distance / scale, bearing / pi]}.

Rewards (`reward`), per step, from the transition's outcome (TelloNPEEnv's: success within the goal radius;
collision when the drone's centre comes within the arena's collision clearance of an obstacle; out_of_bounds
when it leaves the arena; timeout at max_steps), the episode's step count n (this step included), the distance
d (m) to the goal after the step, and the margin m (m): how far the drone's centre is from a collision (its
distance to the nearest obstacle less the collision clearance, or its distance to the bounds if nearer).
Leaving the arena counts as a collision: the seed's rooms have walls, and hitting one is "colliding with
obstacles".

- `simple` (§5.4.1: "+1 for successfully reaching the target", "-1 for colliding with obstacles", "0 for all
  other cases"):  r = +1 on success, -1 on collision or out_of_bounds, 0 otherwise (timeouts included).
- `risk-seeker` (§5.4.2: "Similar rewards as in the Simple Reward strategy", "A smaller negative reward of -0.1
  for colliding with obstacles"):  r = +1 on success, -0.1 on collision or out_of_bounds, 0 otherwise.
- `heuristic` (§5.4.3: "(1000 - num_steps) for reaching the target", "-10000 for colliding with obstacles",
  and "a continuous reward that combines: Instant Reward: proportional to the negative distance from the
  target; Attraction Factor: activated near the target, providing additional rewards for proximity; Repulsion
  Factor: activated near obstacles, imposing penalties"):
      success:                 r = 1000 - n
      collision/out_of_bounds: r = -10000
      otherwise (timeouts included):
          r = -k_d d                                              instant (k_d = 1 per m)
              + [d < r_a] k_a (1 - d / r_a)                       attraction (r_a = 2 m, k_a = 10)
              - [m < r_r] k_r (1 / max(m, m_0) - 1 / r_r)         repulsion (r_r = 0.5 m, k_r = 1, m_0 = 0.05 m)
  The seed gives no coefficients and no shapes for the dense terms; these are our choices (HeuristicReward):
  the distance term literally proportional to the distance (1 per metre per step), the attraction a linear
  ramp from 0 at r_a to k_a at the goal (a 1 m band outside the 1 m goal radius of the home arenas), the
  repulsion the classic APF potential 1/m - 1/r_r (0 at r_r, 18 at m_0), on the margin to a collision so that
  it is the same for an obstacle and a wall. The terminal rewards replace the dense term on their step (the
  seed lists them as separate cases). The seed's coefficients would make the terminal values dominate either
  way: a success is worth 1000 - n, about 900 for the straight 87 steps of `simple`.

`info` is TelloNPEEnv's without the teacher's action and velocity (INFO_KEYS), with `ppo_reward`, `margin`,
`arena` and, on the last step, `episode` ({"r": return, "l": steps}, as Stable-Baselines3's Monitor writes it)
and `is_success`.

Episodes: several TelloNPEEnvs (one per arena) are flown in turn, episode e on `envs[e % len(envs)]`; with
`layout_seed` (e -> seed) episode e's layout is `layout_seed(e)` whatever seed reset is given (training: the
same layouts as `tello-npe train`); without it, the seed reset is given (evaluation: `tello-npe eval`'s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sim.laser import LaserParams, pack_obstacles, scan_with

REWARDS = ("simple", "risk-seeker", "heuristic")
OBSERVATIONS = ("camera", "laser")
ODOMETRY = ("x", "y", "cos_yaw", "sin_yaw", "forward_speed", "left_speed", "yaw_rate")
"""The odometry block of the laser observation, in order."""
COLLISIONS = ("collision", "out_of_bounds")
INFO_KEYS = ("outcome", "clearance", "distance", "path_length", "energy", "steps", "min_clearance")
"""What PPOEnv passes on of TelloNPEEnv's info."""


@dataclass(frozen=True)
class Transition:
    """What a reward reads of one step."""

    outcome: str | None  # TelloNPEEnv's: "success", "collision", "out_of_bounds", "timeout" or None
    steps: int  # steps of the episode so far, this one included
    distance: float  # m from the drone to the goal after the step
    margin: float = math.inf  # m from the drone's centre to a collision (obstacle distance - clearance, or bounds)


def simple_reward(t: Transition) -> float:
    """+1 at the target, -1 on a collision (or leaving the arena), 0 otherwise."""
    if t.outcome == "success":
        return 1.0
    if t.outcome in COLLISIONS:
        return -1.0
    return 0.0


def risk_seeker_reward(t: Transition) -> float:
    """As simple, but -0.1 on a collision."""
    if t.outcome == "success":
        return 1.0
    if t.outcome in COLLISIONS:
        return -0.1
    return 0.0


@dataclass(frozen=True)
class HeuristicReward:
    """The heuristic reward's constants (the module docstring has the formula; the seed gives the first two)."""

    success_steps: float = 1000.0  # success: this minus the episode's steps
    collision: float = -10000.0
    distance_gain: float = 1.0  # k_d, per m per step
    attraction_radius: float = 2.0  # r_a, m from the goal
    attraction_gain: float = 10.0  # k_a, at the goal
    repulsion_radius: float = 0.5  # r_r, m of margin
    repulsion_gain: float = 1.0  # k_r, m
    min_margin: float = 0.05  # m_0, m

    def __call__(self, t: Transition) -> float:
        if t.outcome == "success":
            return self.success_steps - t.steps
        if t.outcome in COLLISIONS:
            return self.collision
        r = -self.distance_gain * t.distance
        if t.distance < self.attraction_radius:
            r += self.attraction_gain * (1.0 - t.distance / self.attraction_radius)
        if t.margin < self.repulsion_radius:
            r -= self.repulsion_gain * (1.0 / max(t.margin, self.min_margin) - 1.0 / self.repulsion_radius)
        return float(r)


def heuristic_reward(t: Transition, params: HeuristicReward | None = None) -> float:
    """(1000 - steps) at the target, -10000 on a collision, else -distance + attraction - repulsion."""
    return (params or HeuristicReward())(t)


def reward_function(name: str, heuristic: HeuristicReward | None = None) -> Callable[[Transition], float]:
    if name == "simple":
        return simple_reward
    if name == "risk-seeker":
        return risk_seeker_reward
    if name == "heuristic":
        return heuristic or HeuristicReward()
    raise ValueError(f"reward: {name!r} is none of {', '.join(REWARDS)}")


def odometry(position, yaw: float, velocity_body, yaw_rate: float, bounds_min, bounds_max,
             max_speed: float) -> np.ndarray:
    """The odometry block (ODOMETRY): position in the bounds as [-1, 1], cos/sin yaw, body velocity / max_speed,
    yaw rate / pi."""
    lo, hi = np.asarray(bounds_min, float)[:2], np.asarray(bounds_max, float)[:2]
    xy = 2.0 * (np.asarray(position, float)[:2] - lo) / (hi - lo) - 1.0
    return np.array([xy[0], xy[1], math.cos(yaw), math.sin(yaw), velocity_body[0] / max_speed,
                     velocity_body[1] / max_speed, yaw_rate / math.pi], dtype=np.float32)


def laser_observation_space(rays: int) -> spaces.Box:
    """[scan (rays) in 0..1, odometry (7), target distance / scale in 0..100 and bearing / pi in -1..1]."""
    low = np.concatenate([np.zeros(rays), [-2.0, -2.0, -1.0, -1.0, -5.0, -5.0, -5.0], [0.0, -1.0]])
    high = np.concatenate([np.ones(rays), [2.0, 2.0, 1.0, 1.0, 5.0, 5.0, 5.0], [100.0, 1.0]])
    return spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)


class PPOEnv(gym.Env):
    """TelloNPEEnv(s) with the seed's observation (laser or camera) and reward (simple, risk-seeker, heuristic)."""

    metadata = {"render_modes": []}

    def __init__(self, envs, observation: str = "laser", reward: str = "simple", laser: LaserParams | None = None,
                 heuristic: HeuristicReward | None = None, layout_seed: Callable[[int], int] | None = None):
        self.envs: Sequence = list(envs) if isinstance(envs, (list, tuple)) else [envs]
        if not self.envs:
            raise ValueError("PPOEnv: no environment")
        if observation not in OBSERVATIONS:
            raise ValueError(f"PPOEnv: observation {observation!r} is none of {', '.join(OBSERVATIONS)}")
        self.observation, self.reward_name = observation, reward
        self.reward_fn = reward_function(reward, heuristic)
        self.laser = laser or LaserParams()
        self.layout_seed = layout_seed
        if observation == "laser":
            for e in self.envs:  # nothing reads the camera: skip rendering (half a step's time)
                e.render_frames = False
            self.observation_space = laser_observation_space(self.laser.rays)
        else:
            self.observation_space = self.envs[0].observation_space
        self.action_space = self.envs[0].action_space
        self.env = self.envs[0]
        self.episodes = 0  # episodes started
        self._packed = None
        self._noise_rng = np.random.default_rng(0)
        self._return, self._steps = 0.0, 0

    # ------------------------------------------------------------ helpers

    def margin(self, clearance: float | None = None) -> float:
        """m from the drone's centre to a collision: to the nearest obstacle less the collision clearance, or to
        the bounds if nearer (negative once collided or out). `clearance`: the twin's, when known."""
        tw = self.env.twin
        clearance = tw.clearance() if clearance is None else clearance
        obstacle = clearance + tw.motion.body_radius - self.env.arena.collision_clearance
        return float(min(obstacle, tw.distance_to_bounds()))

    def scan(self) -> np.ndarray:
        """The laser ranges (m) from the drone's current pose."""
        tw = self.env.twin
        p = tw.position
        a = self.env.arena
        return scan_with(self.laser, p[0], p[1], tw.yaw, self._packed, a.bounds_min, a.bounds_max, z=float(p[2]),
                         rng=self._noise_rng)

    def _observe(self, obs):
        if self.observation == "camera":
            return obs
        tw, e = self.env.twin, self.env
        state = tw.state
        odo = odometry(state.position, state.yaw, state.velocity_body, state.yaw_rate, e.arena.bounds_min,
                       e.arena.bounds_max, e.max_speed)
        scan = (self.scan() / self.laser.max_range).astype(np.float32)
        return np.concatenate([scan, odo, np.asarray(obs["goal"], np.float32)])

    # ------------------------------------------------------------ gym API

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        e = self.episodes
        self.env = self.envs[e % len(self.envs)]
        layout_seed = self.layout_seed(e) if self.layout_seed is not None else seed
        obs, info = self.env.reset(seed=layout_seed, options=options)
        self.episodes += 1
        self._noise_rng = np.random.default_rng(None if layout_seed is None else (int(layout_seed), 0x1A5E))
        self._packed = pack_obstacles(self.env.twin.layout.obstacles)
        self._return, self._steps = 0.0, 0
        info = {**{k: info[k] for k in INFO_KEYS if k in info}, "arena": self.env.arena.name,
                "layout_seed": layout_seed, "margin": self.margin(info.get("clearance"))}
        return self._observe(obs), info

    def step(self, action):
        obs, _, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        margin = self.margin(info.get("clearance"))
        t = Transition(info.get("outcome"), self._steps, float(info["distance"]), margin)
        reward = float(self.reward_fn(t))
        self._return += reward
        # TelloNPEEnv's info less the teacher's action and velocity (no teacher here; SB3 deep-copies every info)
        info = {**{k: info[k] for k in INFO_KEYS if k in info}, "ppo_reward": reward, "margin": margin,
                "arena": self.env.arena.name}
        if terminated or truncated:
            info["episode"] = {"r": self._return, "l": self._steps}
            info["is_success"] = info.get("outcome") == "success"
        return self._observe(obs), reward, terminated, truncated, info

    def close(self):
        for e in self.envs:
            e.close()
