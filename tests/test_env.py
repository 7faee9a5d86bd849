"""The Gymnasium environment: API, reward and ends, the teacher, Stable-Baselines3."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sim.envs  # noqa: F401 - registers the ids
from sim.envs import TelloNPEEnv
from tello_npe.actions import HOVER_INDEX
from tello_npe.arena import parse_arena
from tello_npe.fuzzy import discretise_forward, discretise_lateral

OPEN = parse_arena({
    "name": "open", "bounds": {"min": [-10, -5, 0], "max": [10, 5, 4]},
    "start": {"position": [-8, 0], "jitter": 0.3}, "goals": {"g": {"position": [8, 0, 0.5], "radius": 1.0}},
}, "open")


@pytest.mark.parametrize("env_id", ["TelloNPE-Simple-v0", "TelloNPE-Complex-v0", "TelloNPE-Lab-v0"])
def test_registered_and_checker_passes(env_id):
    env = gym.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert obs["image"].shape == (12, 84, 84) and obs["image"].dtype == np.uint8
    assert obs["goal"].shape == (2,)
    assert set(info) >= {"outcome", "clearance", "teacher_action", "path_length", "energy", "steps"}
    env.close()


def test_any_arena_file_and_paper_size(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text('name = "mine"\n[bounds]\nmin = [-3, -3, 0]\nmax = [3, 3, 3]\n[start]\nposition = [-2, 0]\n'
                    '[goals.g]\nposition = [2, 0, 0.5]\nradius = 0.5\n')
    env = gym.make("TelloNPE-Simple-v0", arena=str(path), image_size=224, frame_stack=4)
    obs, _ = env.reset(seed=1)
    assert obs["image"].shape == (12, 224, 224)
    env.close()


def test_teacher_reaches_the_goal_in_an_empty_arena():
    env = TelloNPEEnv(OPEN, image_size=16)
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        for _ in range(200):
            # the levels are the fuzzy discretisation of the velocity reported beside them
            vx, vy = info["teacher_velocity"]  # fractions of max speed
            assert [discretise_forward(vx), discretise_lateral(vy)] == list(info["teacher_action"])
            obs, reward, terminated, truncated, info = env.step(info["teacher_action"])
            if terminated or truncated:
                break
        assert info["outcome"] == "success"
        assert reward > 10.0  # the +10 and a last step of progress
        assert 15 < info["path_length"] < 17.5  # about straight
    env.close()


def test_drone_side_escape_gets_the_teacher_past_the_lab_box():
    """Seeds 0 and 4 of `lab`: the first teacher hovers in front of the first box until the time limit."""
    from tello_npe.learn.episodes import run_episodes

    outcomes = {}
    for escape in ("goal", "drone"):
        env = TelloNPEEnv("lab", image_size=16, frame_stack=1, max_steps=300, teacher_escape=escape)
        outcomes[escape] = [r["outcome"] for r in run_episodes(None, env, [0, 4], use_teacher=True)]
        env.close()
    assert outcomes == {"goal": ["timeout", "timeout"], "drone": ["success", "success"]}


def test_the_routed_teacher_flies_round_the_boxes_that_hold_the_plain_field():
    """Lab with up to two unmapped boxes in the way, layout seeds 0-7: the plain APF stalls or hits in five, the
    routed teacher (tello_npe.route: the same field pulled at a carrot on the shortest path) reaches all eight."""
    from tello_npe.learn.episodes import run_episodes

    outcomes = {}
    for teacher in ("apf", "routed"):
        env = TelloNPEEnv("lab", image_size=16, frame_stack=1, max_steps=300, teacher_escape="drone", teacher=teacher,
                          surprise=2, render_frames=False)
        outcomes[teacher] = [r["outcome"] for r in run_episodes(None, env, range(8), use_teacher=True)]
        env.close()
    assert outcomes["apf"].count("success") == 3
    assert outcomes["routed"] == ["success"] * 8


@pytest.mark.parametrize("kwargs, message", [
    ({"teacher": "expert"}, "teacher 'expert' is none of apf, routed"),
    ({"teacher": "routed", "teacher_view_deg": 35.0, "teacher_memory": True}, "reads the map"),
    ({"goal_input": "carrot"}, "goal_input 'carrot' is none of goal, route"),
])
def test_a_teacher_that_is_not_there_is_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        TelloNPEEnv(OPEN, image_size=16, **kwargs)


def test_reward_shaping_and_timeout():
    env = TelloNPEEnv(OPEN, image_size=16, max_steps=5)
    obs, info = env.reset(seed=0)
    d0 = info["distance"]
    obs, reward, terminated, truncated, info = env.step([4, HOVER_INDEX])  # full speed ahead
    assert reward == pytest.approx(0.1 * (d0 - info["distance"]) - 0.002)
    for _ in range(4):
        obs, reward, terminated, truncated, info = env.step([HOVER_INDEX, HOVER_INDEX])
    assert truncated and not terminated and info["outcome"] == "timeout"


def test_leaving_the_bounds_ends_with_penalty():
    env = TelloNPEEnv(OPEN, image_size=16)
    obs, info = env.reset(seed=0)
    for _ in range(60):
        obs, reward, terminated, truncated, info = env.step([HOVER_INDEX, 4])  # left, into the wall
        if terminated:
            break
    assert info["outcome"] == "out_of_bounds" and reward < -0.9


def test_collision_ends_with_penalty():
    env = TelloNPEEnv("simple", image_size=16)
    outcomes = set()
    for seed in range(6):
        obs, info = env.reset(seed=seed)
        for _ in range(200):
            obs, reward, terminated, truncated, info = env.step([4, HOVER_INDEX])  # straight, blind
            if terminated or truncated:
                break
        outcomes.add(info["outcome"])
        if info["outcome"] == "collision":
            assert reward < -0.9 and info["clearance"] < env.arena.collision_clearance
    assert "collision" in outcomes


def _straight_ahead(env, seed, steps=200):
    obs, info = env.reset(seed=seed) if not isinstance(seed, dict) else env.reset(seed=0, options=seed)
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step([4, HOVER_INDEX])  # full speed ahead, blind
        if terminated or truncated:
            break
    return info


def test_supervised_steps_go_through_the_flights_keep_out():
    """Flown blind at the lab's boxes, an unsupervised drone hits one within ten steps; through the flight's
    supervisor it is slowed and slid along, held at least the keep-out (0.15 m) off every box, for far longer."""
    from tello_npe.flight.supervisor import SupervisorConfig

    plain = TelloNPEEnv("lab", image_size=16, frame_stack=1, render_frames=False)
    held = TelloNPEEnv("lab", image_size=16, frame_stack=1, render_frames=False, supervised=True)
    for seed in range(3):
        fast = _straight_ahead(plain, seed)
        assert fast["outcome"] == "collision" and fast["steps"] <= 10 and plain.kept_out_steps == 0
        slow = _straight_ahead(held, seed)
        assert slow["steps"] >= 3 * fast["steps"], (seed, fast["steps"], slow["steps"])
        assert held.kept_out_steps >= slow["steps"] // 2
        assert slow["min_clearance"] >= SupervisorConfig().obstacle_keep_out
    plain.close()
    held.close()


def test_supervised_steps_leave_the_surprise_boxes_to_the_policy():
    """A box the arena file does not have gets no keep-out, as in `fly --sim --surprise`: flown blind at it, the
    supervised drone hits it as soon as the unsupervised one does."""
    import dataclasses

    from tello_npe.arena import Box

    hits = []
    for supervised in (False, True):
        env = TelloNPEEnv(OPEN, image_size=16, frame_stack=1, render_frames=False, supervised=supervised)
        env.reset(seed=0)
        box = Box(-4.0, float(env.twin.layout.start_xy[1]), (0.5, 0.5, 1.5), kind="surprise")
        layout = dataclasses.replace(env.twin.layout, obstacles=(box,))
        info = _straight_ahead(env, {"layout": layout})
        hits.append((info["outcome"], info["steps"]))
        env.close()
    assert hits[0] == hits[1] and hits[0][0] == "collision"


def test_supervisor_speeds_asks_the_flights_supervisor_what_the_shield_asks():
    """In front of a mapped box, full speed ahead is held still and half speed sideways is not; without the
    supervisor nothing is cut."""
    import dataclasses

    from tello_npe.arena import Box
    from tello_npe.flight.shield import STALL_SPEED

    for supervised in (False, True):
        env = TelloNPEEnv(OPEN, image_size=16, frame_stack=1, render_frames=False, supervised=supervised)
        env.reset(seed=0)
        x, y = (float(v) for v in env.twin.position[:2])
        layout = dataclasses.replace(env.twin.layout, obstacles=(Box(x + 0.9, y, (0.6, 1.0, 1.8)),))
        env.reset(seed=0, options={"layout": layout})
        for _ in range(4 if supervised else 0):  # drift towards the face until the held check stops the drone
            env.step([4, HOVER_INDEX])
        ahead, aside = env.supervisor_speeds(4, HOVER_INDEX), env.supervisor_speeds(HOVER_INDEX, 3)
        assert ahead[0] == pytest.approx(1.0) and aside[0] == pytest.approx(0.5)
        if supervised:
            assert ahead[1] < STALL_SPEED and aside[1] >= STALL_SPEED
        else:
            assert ahead[1] == ahead[0] and aside[1] == aside[0]
        env.close()


def test_supervised_steps_keep_inside_the_geofence():
    """Flown into a wall, a supervised drone is held inside the flight's geofence where an unsupervised one leaves
    the room."""
    ends = []
    for supervised in (False, True):
        env = TelloNPEEnv(OPEN, image_size=16, max_steps=60, render_frames=False, supervised=supervised)
        env.reset(seed=0)
        for _ in range(60):
            obs, reward, terminated, truncated, info = env.step([HOVER_INDEX, 4])  # left, into the wall
            if terminated or truncated:
                break
        ends.append((info["outcome"], env.kept_out_steps))
        env.close()
    assert ends[0] == ("out_of_bounds", 0)
    assert ends[1][0] == "timeout" and ends[1][1] > 0



def test_an_empty_map_keeps_the_fence_and_leaves_every_box_to_the_policy():
    """`map_obstacles=False` (the training setting `fenced`): flown blind at the lab's boxes the drone is slowed
    by the fence's held-command horizon yet still hits a box, where the mapped supervisor holds it off every
    one; flown into a wall it is held inside the fence as the mapped one is."""
    fenced = TelloNPEEnv("lab", image_size=16, frame_stack=1, render_frames=False, supervised=True,
                         map_obstacles=False)
    for seed in range(3):
        blind = _straight_ahead(fenced, seed)
        assert blind["outcome"] == "collision" and fenced.kept_out_steps > 0, (seed, blind["outcome"])
    fenced.close()
    env = TelloNPEEnv(OPEN, image_size=16, max_steps=60, render_frames=False, supervised=True, map_obstacles=False)
    env.reset(seed=0)
    for _ in range(60):
        obs, reward, terminated, truncated, info = env.step([HOVER_INDEX, 4])  # left, into the wall
        if terminated or truncated:
            break
    assert info["outcome"] == "timeout" and env.kept_out_steps > 0
    env.close()


def test_supervised_steps_take_the_flights_supervisor_config():
    """`supervisor=` is a flight.toml's [supervisor]: a horizontal speed cap of 0.3 m/s holds a full-speed step to
    it, where the default config lets the drone reach its full speed."""
    from tello_npe.flight.supervisor import SupervisorConfig

    speeds = []
    for config in (None, SupervisorConfig(max_horizontal_speed=0.3)):
        env = TelloNPEEnv(OPEN, image_size=16, frame_stack=1, render_frames=False, supervised=True, supervisor=config)
        env.reset(seed=0)
        start = env.twin.position.copy()
        for _ in range(5):
            env.step([4, 2])  # full speed ahead, in the open
        speeds.append(float(np.hypot(*(env.twin.position - start)[:2])) / (5 * env.step_seconds))
        env.close()
    assert speeds[0] > 0.6 and speeds[1] <= 0.3 + 1e-6, speeds

def test_seeded_episodes_are_identical():
    def run():
        env = TelloNPEEnv("complex", image_size=32)
        obs, info = env.reset(seed=11)
        frames = [obs["image"]]
        for a in [(4, 2), (3, 1), (2, 4)]:
            obs, *_ = env.step(a)
            frames.append(obs["image"])
        env.close()
        return np.stack(frames), info["distance"]
    (a, da), (b, db) = run(), run()
    assert np.array_equal(a, b) and da == db


def test_frame_stack_shifts_oldest_first():
    env = TelloNPEEnv(OPEN, image_size=16, frame_stack=3)
    obs, _ = env.reset(seed=0)
    first = obs["image"][-3:].copy()
    obs, *_ = env.step([4, 2])
    assert np.array_equal(obs["image"][3:6], first)  # the previous newest moved one slot older


def test_the_goal_vector_is_the_newest_one():
    """The observation's goal features are those of the state it ends at (the twin gives no goal history)."""
    from tello_npe.geometry import goal_vector
    from tello_npe.observation import goal_features

    env = TelloNPEEnv(OPEN, image_size=16, frame_stack=3, frame_spacing=3)
    assert env.observation_space["goal"].shape == (2,)
    obs, _ = env.reset(seed=0)
    for _ in range(4):
        d, b = goal_vector(env.twin.position[:2], env.twin.yaw, env.twin.layout.goal.position[:2])
        assert np.allclose(obs["goal"], goal_features(d, b, env.distance_scale))
        assert obs["goal"].dtype == np.float32 and env.observation_space["goal"].contains(obs["goal"])
        obs, *_ = env.step([4, 3])
    env.close()


def test_the_route_goal_input_points_down_the_route_through_the_layouts_walls_only():
    """goal_input "route": the goal features are WallRoute's, planned on the layout's obstacles of kind wall (not
    its furniture), as `fly` plans them; in a room with no wall they are the goal's, exactly."""
    from tello_npe.observation import goal_features
    from tello_npe.route import WallRoute, mapped_walls

    env = TelloNPEEnv("halls", image_size=16, goal_input="route")
    blocked = 0
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        layout, a = env.twin.layout, env.arena
        walls = mapped_walls(layout.obstacles)
        assert walls and len(walls) < len(layout.obstacles)
        route = WallRoute.plan(a.bounds_min, a.bounds_max, a.collision_clearance, walls, layout.goal.position[:2],
                               layout.goal.radius, env.altitude)
        for _ in range(3):
            xy = env.twin.position[:2]
            assert np.allclose(obs["goal"], goal_features(*route.goal_vector(xy, env.twin.yaw), env.distance_scale))
            blocked += route.sight_blocked(xy)
            obs, *_ = env.step([3, 2])
    assert blocked  # halls' partitions stand between the start and the goal
    env.close()
    by_route, by_goal = (TelloNPEEnv("lab", image_size=16, goal_input=g) for g in ("route", "goal"))
    for env in (by_route, by_goal):
        env.obs = [env.reset(seed=4)[0]["goal"]] + [env.step([4, 1])[0]["goal"] for _ in range(3)]
    assert np.array_equal(np.array(by_route.obs), np.array(by_goal.obs))
    by_route.close(), by_goal.close()


def test_the_teacher_is_the_shipped_apf():
    """The field repels from the obstacles inflated by the collision clearance, with the authors' gain and one
    repulsion's worth of swirl, sliding the way `teacher_escape` says; `apf` replaces it whole."""
    from tello_npe.apf import APFParams

    env = TelloNPEEnv("complex", image_size=16, frame_stack=1, teacher_escape="drone")
    p = env.apf_params
    assert (p.safety_margin, p.repulsion_gain, p.tangential_gain, p.escape_side, p.view_half_angle) == (
        env.arena.collision_clearance, 1.0, 1.0, "drone", None)
    env.close()
    authors = TelloNPEEnv("complex", image_size=16, frame_stack=1, apf=APFParams())
    assert authors.apf_params == APFParams()
    authors.close()


def test_stable_baselines3_ppo_trains_on_it():
    from stable_baselines3 import PPO

    env = TelloNPEEnv(OPEN, image_size=36, frame_stack=2, max_steps=20)
    model = PPO("MultiInputPolicy", env, n_steps=32, batch_size=16, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=64)
    action, _ = model.predict(env.reset(seed=0)[0], deterministic=True)
    assert env.action_space.contains(action)
    env.close()


def _fly(env, action, layout, steps=200):
    env.reset(seed=0, options={"layout": layout})
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    return info


def test_a_collision_says_where_the_obstacle_was_and_whether_the_camera_saw_it():
    """Flown into a box ahead, the hit is in view at a bearing near 0; slid sideways into a box on its left, out
    of view at about +90 deg (CCW positive); into the wall on its right, a wall at about -90 deg."""
    import dataclasses

    from tello_npe.arena import Box

    env = TelloNPEEnv(OPEN, image_size=16, frame_stack=1, render_frames=False)
    env.reset(seed=0)
    x, y = (float(v) for v in env.twin.layout.start_xy)
    start = dataclasses.replace(env.twin.layout, start_yaw=0.0)
    ahead = _fly(env, [4, HOVER_INDEX], dataclasses.replace(start, obstacles=(Box(x + 2.0, y, (0.5, 0.5, 1.5)),)))
    left = _fly(env, [HOVER_INDEX, 4],
                dataclasses.replace(start, obstacles=(Box(x, y + 1.5, (0.5, 0.5, 1.5), kind="surprise"),)))
    wall = _fly(env, [HOVER_INDEX, 0], dataclasses.replace(start, obstacles=()))
    env.close()
    assert ahead["outcome"] == "collision" and ahead["hit"]["what"] == "obstacle"
    assert abs(ahead["hit"]["bearing_deg"]) < 5 and ahead["hit"]["in_view"]
    assert 30 < ahead["hit"]["half_view_deg"] < 40  # the twin's 82.6 deg diagonal: 70 deg across
    assert left["outcome"] == "collision" and left["hit"]["what"] == "surprise"
    assert abs(left["hit"]["bearing_deg"] - 90) < 5 and not left["hit"]["in_view"]
    assert wall["outcome"] == "out_of_bounds" and wall["hit"]["what"] == "wall"
    assert abs(wall["hit"]["bearing_deg"] + 90) < 1e-6 and not wall["hit"]["in_view"]


def test_eval_counts_the_hits_out_of_view():
    from tello_npe.learn.evaluate import summarise

    base = {"steps": 10, "path_length": 1.0, "energy": 1.0, "min_clearance": 0.0}
    results = [dict(base, outcome="success"), dict(base, outcome="timeout"),
               dict(base, outcome="collision", hit={"bearing_deg": 80.0, "in_view": False, "what": "surprise"}),
               dict(base, outcome="collision", hit={"bearing_deg": 5.0, "in_view": True, "what": "obstacle"}),
               dict(base, outcome="out_of_bounds", hit={"bearing_deg": 180.0, "in_view": False, "what": "wall"})]
    s = summarise(results)
    assert (s["hits"], s["hits_out_of_view"], s["hits_wall"], s["hits_surprise"]) == (3, 2, 1, 1)


def test_a_contact_collision_lets_the_drone_nearer_than_the_clearance():
    # "contact" is a flight's judgement (the twin's crash); "clearance" training's and eval's, which ends sooner
    arena = parse_arena({"name": "wall-ahead", "bounds": {"min": [0, 0, 0], "max": [8, 4, 3]},
                         "start": {"position": [1, 2], "yaw_deg": 0}, "safety": {"collision_clearance": 0.3},
                         "goals": {"g": {"position": [7, 2, 1], "radius": 0.3}},
                         "obstacles": [{"shape": "box", "position": [4, 2], "size": [0.5, 1.0, 2.0]}]})
    ends = {}
    for collision in ("clearance", "contact"):
        env = TelloNPEEnv(arena, image_size=16, frame_stack=1, collision=collision)
        env.reset(seed=0)
        while True:
            _, _, terminated, truncated, info = env.step(np.array([4, 2]))  # full speed ahead, at the box
            if terminated or truncated:
                break
        ends[collision] = (info["outcome"], info["clearance"])
        env.close()
    assert ends["clearance"][0] == ends["contact"][0] == "collision"
    assert ends["clearance"][1] > 0.0 >= ends["contact"][1]
    with pytest.raises(ValueError, match="collision 'touch'"):
        TelloNPEEnv(arena, image_size=16, frame_stack=1, collision="touch")
