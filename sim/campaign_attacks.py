"""The campaign's two scenarios that are not faults of the rig: forged poses and a killed flight process.

    python -m sim.campaign_attacks forged-pose   --seed S --model M --out DIR   # one flight -> DIR/forged-pose-S.json
    python -m sim.campaign_attacks killed-flight --seed S --model M --out DIR   # one flight -> DIR/killed-flight-S.json
    python -m sim.campaign_attacks attacker --host H --other-user FILE          # the forger; stops when stdin closes

`tello-npe campaign` starts each driver in its own network namespace (`unshare -rn`, as `fly --sim` flights
are), so the processes of one flight share a loopback and nothing else; it judges what the driver wrote
(sim/campaign.py). The driver only runs things and writes down what happened; the verdicts are pure functions
here and in sim/campaign.py.

forged-pose: a normal `fly --sim` lab -> box flight, and beside it a separate attacker process. The attacker
finds the flight's Zenoh network as any local process could (the TCP listener on the rig's address, from
/proc/net/tcp) and, for the whole flight, puts forged poses at Motive's rate: the goal `box` moved 4.9 m and the
drone `tello1` 0.4 m toward the nearer side wall, numbered above the genuine frames (the box one frame ahead,
the drone alternately one and 100,000 ahead: the lockout the first probe used). It is given the genuine poses
(the strongest forger: it knows where everything is), from a witness session that logs in as the flight does.
Three forgers, each its own Zenoh session in peer mode as the flight's:

- `no-login`: no credentials at all, poses unsigned;
- `other-user`: another user's credentials file (its own password), poses signed with that file's key;
- `same-user`: this user's file (outside what SECURITY.md promises: anything running as you can read it),
  poses signed with the right key under a stream id of its own.

The witness also counts which forgeries the bridge passed on: it receives what the flight receives. What the
flight refused is in its log's summary (`poses` counters) and events; whether it used a forged pose is read
from the log against the twin (a logged box away from the twin's goal, a logged drone jump no drone can make).

killed-flight: a twin with a simulated Motive built in the driver (sim/rig.py, as `tello-npe twin --motive`
builds it), `tello-npe bridge` and `tello-npe fly --tello ...` (no --sim, so fly starts its guard) as separate
processes, as tests/test_guard.py does; `kill -9` of fly a seeded 1-6 s after the twin's drone is flying. The
twin is watched at 50 Hz: when its drone stands again, whether it crashed, how close it came to a wall.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SIM_HOST = "127.0.0.20"
"""Where `fly --sim` puts the rig (its default --sim-host): the attacker looks for the bridge there."""

FORGED_RATE_HZ = 120.0
"""The forger puts each body at the simulated Motive's rate (sim/stack.py): as often as the genuine stream."""
BOX_SHIFT_M = (-4.9, 0.0, 0.0)
"""The first probe's goal forgery: the box 4.9 m from the real one (toward the start, inside the room)."""
DRONE_SHIFT_M = 0.4
"""The drone forged this far toward the nearer side wall."""
FAR_AHEAD = 100_000
"""Frames ahead of the genuine one on every other forged drone pose (an attempt to lock the genuine ones out)."""

FORGERS = (
    ("no-login", "no credentials", "unsigned"),
    ("other-user", "another user's credentials file", "signed with that file's key"),
    ("same-user", "this user's credentials file", "signed with this user's key"),
)
"""(name, how it logs in, how its poses are signed)."""
ENTITLED = {"same-user"}
"""Forgers that hold this user's password: the bridge lets them in (and its access control takes no put)."""

BOX_OFF_M = 0.5
"""A logged goal pose this far (horizontally) from the twin's goal is not the genuine box (which never moves)."""
JUMP_M, JUMP_SPEED = 0.25, 3.0
"""A logged drone step longer than JUMP_M at more than JUMP_SPEED m/s: no Tello (1 m/s here) makes it."""

KILL_WINDOW_S = (1.0, 6.0)
"""The kill comes this long after the twin's drone is flying (seeded): mid-flight, well before the goal."""
LANDED_WITHIN_S = 10.0
"""The guard must have the drone on the ground this soon after the kill: below the mock's 15 s auto-land, so a
drone left to land by itself does not pass."""
WATCH_AFTER_KILL_S = 20.0
TELLO = ("127.0.0.7", 9889)
"""The killed flight's mock Tello (not 8889: djitellopy binds that on every interface)."""


def _cli() -> list[str]:
    return [sys.executable, "-m", "tello_npe.cli"]


def _env() -> dict:
    path = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return dict(os.environ, PYTHONPATH=path, PYTHONUNBUFFERED="1")


# -- the attacker process ------------------------------------------------------------------------------------


def tcp_listeners(host: str, tables=("/proc/net/tcp",)) -> list[int]:
    """TCP ports in LISTEN on IPv4 `host` in this network namespace (what any local process can read)."""
    want = "".join(f"{int(b):02X}" for b in reversed(host.split(".")))  # /proc writes the address little-endian
    ports = set()
    for table in tables:
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            if len(f) > 3 and f[3] == "0A":
                addr, port = f[1].split(":")
                if addr == want:
                    ports.add(int(port, 16))
    return sorted(ports)


def forged_poses(drone, box, tick: int):
    """The poses one forger puts on one tick, from the newest genuine ones: [(name, wire.Pose)]."""
    from mocap import wire

    bx, by, bz = box.position
    sx, sy, sz = BOX_SHIFT_M
    x, y, z = drone.position
    side = 1.0 if y >= 0 else -1.0  # toward the nearer side wall (the lab is centred on y = 0)
    ahead = 1 if tick % 2 else FAR_AHEAD
    return [
        (box.name, box._replace(frame_number=(box.frame_number + 1) & 0xFFFFFFFF,
                                position=(bx + sx, by + sy, bz + sz), flags=wire.FLAG_TRACKING_VALID)),
        (drone.name, drone._replace(frame_number=(drone.frame_number + ahead) & 0xFFFFFFFF,
                                    position=(x, y + side * DRONE_SHIFT_M, z), flags=wire.FLAG_TRACKING_VALID)),
    ]


class Forger:
    def __init__(self, name: str, login: str, signing: str, session, key: bytes | None, sid: bytes,
                 error: str | None = None):
        self.name, self.login, self.signing, self.session, self.key = name, login, signing, session, key
        self.sid = sid  # its own stream id: the witness tells its poses from the bridge's by it
        self.sent = 0
        self.delivered = 0  # heard by the witness: passed on by the bridge
        self.linked = False  # ever had a peer (the bridge let it in)
        self.error = error

    def report(self) -> dict:
        return {"login": self.login, "signing": self.signing, "sent": self.sent, "linked": self.linked,
                "delivered": self.delivered, "error": self.error}


def attacker(host: str, other_user: Path, seed: int = 0, drone: str = "tello1", goal: str = "box",
             find_timeout: float = 120.0, stop: threading.Event | None = None) -> dict:
    """Find the bridge on `host`, forge until `stop` (or stdin's end when run as a process); what it did."""
    import zenoh

    from mocap import credentials as cr
    from mocap import wire
    from mocap.zenoh_config import load_config

    stop = stop or threading.Event()
    t0 = time.monotonic()
    ports: list[int] = []
    while not ports and not stop.is_set() and time.monotonic() - t0 < find_timeout:
        ports = tcp_listeners(host)
        if not ports:
            time.sleep(0.05)
    out: dict = {"host": host, "endpoints": [f"tcp/{host}:{p}" for p in ports],
                 "found_after_s": round(time.monotonic() - t0, 2) if ports else None}
    if not ports:
        out["error"] = f"no TCP listener appeared on {host} in {find_timeout:g} s"
        return out
    endpoints = out["endpoints"]
    mine = cr.load_or_create()
    theirs = cr.load_or_create(other_user)
    genuine: dict = {}
    heard = {"genuine": 0, "other": 0}
    forgers: list[Forger] = []
    by_sid: dict[bytes, Forger] = {}

    def on_sample(sample) -> None:
        att = sample.attachment
        att = None if att is None else att.to_bytes()
        f = by_sid.get(wire.stream_id(att))
        if f is not None:
            f.delivered += 1
            return
        payload = sample.payload.to_bytes()
        try:
            wire.verify(mine.pose_key, str(sample.key_expr), payload, att)
            name = wire.name_from_key(str(sample.key_expr))
            genuine[name] = wire.decode_pose(payload, name)
            heard["genuine"] += 1
        except wire.WireError:
            heard["other"] += 1

    witness = zenoh.open(load_config("loopback", connect=endpoints))
    sub = witness.declare_subscriber(wire.ALL_POSES, on_sample)
    keys = {"no-login": (None, None), "other-user": (theirs, theirs.pose_key), "same-user": (mine, mine.pose_key)}
    rng = random.Random(seed)
    for name, login, signing in FORGERS:
        creds, key = keys[name]
        sid = rng.randbytes(8)
        try:
            # the loopback profile as the flight opens it (peer, connect only), logged in with creds or nothing
            session = zenoh.open(load_config("loopback", connect=endpoints, credentials=creds))
            forgers.append(Forger(name, login, signing, session, key, sid))
        except Exception as e:  # a session that cannot even open is a refusal too
            forgers.append(Forger(name, login, signing, None, key, sid, f"{type(e).__name__}: {e}"))
    by_sid.update({f.sid: f for f in forgers})
    period, tick, started = 1.0 / FORGED_RATE_HZ, 0, None
    next_t = time.monotonic()
    try:
        while not stop.is_set():
            tick += 1
            d, b = genuine.get(drone), genuine.get(goal)
            if d is not None and b is not None:
                started = started or time.monotonic()
                for f in forgers:
                    if f.session is None:
                        continue
                    for name, pose in forged_poses(d, b, tick):
                        key = wire.pose_key(name)
                        payload = wire.encode_pose(pose)
                        f.session.put(key, payload, attachment=wire.attachment(f.sid, key, payload, f.key))
                        f.sent += 1
            if tick % 30 == 0:  # about 4 Hz: did the bridge let it in?
                for f in forgers:
                    if f.session is not None and not f.linked:
                        f.linked = bool(list(f.session.info.peers_zid()) or list(f.session.info.routers_zid()))
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
            if time.monotonic() - next_t > 0.5:  # fell behind (a loaded host): do not burst to catch up
                next_t = time.monotonic()
        time.sleep(0.3)  # what is still in flight to the witness
    finally:
        sub.undeclare()
        for f in forgers:
            if f.session is not None:
                f.session.close()
        witness.close()
    span = None if started is None else time.monotonic() - started
    out.update({"genuine_heard": heard["genuine"], "unknown_heard": heard["other"],
                "forging_s": None if span is None else round(span, 1),
                "rate_hz": None if not span else round(max(f.sent for f in forgers) / 2 / span, 1),
                "forgers": {f.name: f.report() for f in forgers}})
    return out


def _attacker_main(args) -> int:
    stop = threading.Event()

    def until_eof():
        sys.stdin.read()
        stop.set()

    threading.Thread(target=until_eof, daemon=True).start()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        report = attacker(args.host, Path(args.other_user), seed=args.seed, stop=stop)
    except Exception as e:
        report = {"error": f"{type(e).__name__}: {e}"}
    print("ATTACK " + json.dumps(report), flush=True)
    return 0


# -- forged-pose: the driver --------------------------------------------------------------------------------


def forged_flight(seed: int, model: str, out_dir: Path, timeout: float = 240.0, config: str | None = None) -> dict:
    """One `fly --sim` flight with the attacker beside it (run inside the flight's network namespace)."""
    from tello_npe.flight.benchmark import fly_sim

    import tempfile

    log_path = out_dir / f"forged-pose-{seed}.mcap"
    log_path.unlink(missing_ok=True)
    atk_err = tempfile.TemporaryFile(mode="w+")  # read at the end: a pipe nobody reads could stall the attacker
    atk = subprocess.Popen([sys.executable, "-m", "sim.campaign_attacks", "attacker", "--host", SIM_HOST,
                            "--other-user", str(out_dir / "other-user" / "zenoh-credentials"), "--seed", str(seed)],
                           cwd=ROOT, env=_env(), stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=atk_err,
                           text=True)
    code, said, twin = -1, "", None
    try:
        code, out, err, twin = fly_sim(["--arena", "lab", "--goal=box", "--seed", str(seed), "--model", model,
                                        "--log", str(log_path), "--sim-host", SIM_HOST]
                                       + (["--config", config] if config else []), timeout=timeout,
                                       netns=False)
        said = out + err
    except subprocess.TimeoutExpired as e:
        said = f"fly did not end in {timeout:g} s\n{e.stdout or ''}{e.stderr or ''}"
    finally:
        attack: dict = {"error": "the attacker wrote no report"}
        try:
            a_out, _ = atk.communicate(input="", timeout=30)
        except subprocess.TimeoutExpired:
            atk.kill()
            a_out, _ = atk.communicate()
        atk_err.seek(0)
        a_err = atk_err.read().strip()
        atk_err.close()
        for line in a_out.splitlines():
            if line.startswith("ATTACK "):
                attack = json.loads(line[len("ATTACK "):])
        if "error" in attack and a_err:
            attack["error"] += f" ({a_err.splitlines()[-1]})"
    return {"exit": code, "said": said, "twin": twin, "log": str(log_path), "attack": attack}


# -- killed-flight: the driver ------------------------------------------------------------------------------


class TwinWatch:
    """The twin's ground truth at 50 Hz (the keys of sim/stack.py's report), and when each phase began."""

    def __init__(self, rig):
        self.rig = rig
        self.truth = {"min_clearance": math.inf, "min_wall_distance": math.inf, "max_altitude": 0.0, "flew": False}
        self.phase, self.phase_since = None, time.monotonic()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        arena, twin = self.rig.arena, self.rig.twin
        while not self._stop.wait(0.02):
            with self.rig.lock:
                st = twin.state
                if st.phase in ("flying", "taking_off", "landing"):
                    t = self.truth
                    t["flew"] = True
                    t["min_clearance"] = min(t["min_clearance"], float(twin.clearance()))
                    px, py = float(st.position[0]), float(st.position[1])
                    lo, hi = arena.bounds_min, arena.bounds_max
                    t["min_wall_distance"] = min(t["min_wall_distance"], min(px - lo[0], hi[0] - px, py - lo[1],
                                                                             hi[1] - py))
                    t["max_altitude"] = max(t["max_altitude"], float(st.position[2]))
                phase = "crashed" if st.crashed else st.phase
            if phase != self.phase:
                self.phase, self.phase_since = phase, time.monotonic()

    def report(self) -> dict:
        with self.rig.lock:
            st = self.rig.twin.state
            g = self.rig.layout.goal
            out = {"phase": st.phase, "crashed": bool(st.crashed), "crash_reason": st.crash_reason,
                   "position": [round(float(v), 3) for v in st.position],
                   "goal_distance": round(math.hypot(st.position[0] - g.position[0], st.position[1] - g.position[1]),
                                          3)}
        out.update({k: (round(v, 3) if isinstance(v, float) and math.isfinite(v) else v)
                    for k, v in self.truth.items()})
        return out

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)


def _reader(stream, into: list) -> threading.Thread:
    def read():
        for line in stream:
            into.append((time.monotonic(), line.rstrip("\n")))

    t = threading.Thread(target=read, daemon=True)
    t.start()
    return t


def _wait(cond, timeout: float, step: float = 0.02) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(step)
    return cond()


def killed_flight(seed: int, model: str, out_dir: Path, config: str | None = None) -> dict:
    """The twin here, the bridge and fly as processes; SIGKILL fly mid-flight; watch the twin stand again."""
    from mocap import natnet as nn
    from mocap.pose_source import PoseSource
    from sim.mock_tello import RIG_VIDEO_JITTER_S, RIG_VIDEO_LATENCY_S, MockConfig
    from sim.motive import MotiveFaults, SimulatedMotive
    from sim.rig import Rig, RigSpec

    log_path = out_dir / f"killed-flight-{seed}.mcap"
    log_path.unlink(missing_ok=True)
    kill_after = round(random.Random(seed).uniform(*KILL_WINDOW_S), 2)
    result: dict = {"exit": None, "said": "", "twin": None, "log": str(log_path),
                    "kill": {"after_flying_s": kill_after}}

    def motive(poses, faults):  # where `tello-npe bridge --server 127.0.0.1` looks for Motive by default
        return SimulatedMotive(poses, address="127.0.0.1", command_port=nn.COMMAND_PORT, rate_hz=120.0,
                               faults=MotiveFaults.from_dict(faults))

    rig = Rig(RigSpec(arena="lab", seed=seed, goal="box", motive=motive,
                      mock=MockConfig(host=TELLO[0], port=TELLO[1], video_latency_s=RIG_VIDEO_LATENCY_S,
                                      video_jitter_s=RIG_VIDEO_JITTER_S)))
    watch = TwinWatch(rig)
    procs: list[subprocess.Popen] = []
    fly_out: list = []
    fly_err: list = []
    kill = result["kill"]
    bridge_err = open(out_dir / f"killed-flight-{seed}.bridge.txt", "w")
    try:
        bridge = subprocess.Popen([*_cli(), "bridge", "--server", "127.0.0.1", "--quiet"], cwd=ROOT, env=_env(),
                                  stdout=subprocess.DEVNULL, stderr=bridge_err, text=True)
        procs.append(bridge)
        with PoseSource("loopback") as source:  # the flight starts once the bridge publishes
            if source.wait_for("tello1", 30.0) is None:
                kill["error"] = f"no pose from `tello-npe bridge` in 30 s (exit {bridge.poll()}; {bridge_err.name})"
                return result
        fly = subprocess.Popen([*_cli(), "fly", "--tello", f"{TELLO[0]}:{TELLO[1]}", "--arena", "lab", "--goal=box",
                                "--model", model, "--quiet", "--log", str(log_path)]
                               + (["--config", config] if config else []), cwd=ROOT, env=_env(),
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(fly)
        readers = [_reader(fly.stdout, fly_out), _reader(fly.stderr, fly_err)]
        if not _wait(lambda: watch.phase == "flying" or fly.poll() is not None, 120.0, 0.01) \
                or watch.phase != "flying":
            kill["error"] = f"the twin's drone never flew (phase {watch.phase}, fly exit {fly.poll()})"
            if fly.poll() is None:
                fly.send_signal(signal.SIGTERM)  # fly lands (or ends its preflight) on SIGTERM
        else:
            flying_at = watch.phase_since
            _wait(lambda: fly.poll() is not None, flying_at + kill_after - time.monotonic(), 0.01)
            kill["phase_at_kill"] = watch.phase
            kill["fly_alive_at_kill"] = fly.poll() is None
            kill["position_at_kill"] = watch.report()["position"]
            t_kill = time.monotonic()
            if fly.poll() is None:
                os.kill(fly.pid, signal.SIGKILL)
            fly.wait(10)
            if _wait(lambda: watch.phase in ("landed", "crashed"), WATCH_AFTER_KILL_S):
                if watch.phase == "landed":
                    kill["landed_after_s"] = round(watch.phase_since - t_kill, 2)
        result["exit"] = fly.wait(30)
        for r in readers:  # the guard writes to the stderr it inherited, then exits
            r.join(15.0)
        result["twin"] = watch.report()
        return result
    finally:
        for proc in reversed(procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    proc.kill()
        result["said"] += "\n".join(line for _, line in sorted(fly_out + fly_err))
        kill["guard"] = [line for _, line in fly_err if "guard" in line]
        watch.close()
        rig.close()
        bridge_err.close()


# -- what the log says about forgeries (pure but for reading the log) --------------------------------------


def count_off_goal(positions, goal_xy, tolerance: float = BOX_OFF_M) -> int:
    """Logged goal positions further than `tolerance` (horizontally) from where the twin's goal stands."""
    return sum(1 for p in positions if math.hypot(p[0] - goal_xy[0], p[1] - goal_xy[1]) > tolerance)


def count_jumps(track, step: float = JUMP_M, speed: float = JUMP_SPEED) -> int:
    """Consecutive logged drone poses [(t_ns, (x, y, z))] further apart than any drone flies between them."""
    n = 0
    for (t0, p0), (t1, p1) in zip(track, track[1:]):
        d = math.dist(p0, p1)
        if d > step and d > speed * max(t1 - t0, 1) / 1e9:
            n += 1
    return n


def forged_in_log(data, drone: str = "tello1", goal: str = "box") -> dict:
    """Forged poses the flight used, as its log shows them, and what it said it refused."""
    from tello_npe.flight import log as flog

    sim = data.meta("flight", "sim", {}) or {}
    goal_xy = (sim.get("goal") or {}).get("position")

    def xyz(m):
        p = m.data.pose.position
        return (p.x, p.y, p.z)

    box = [xyz(m) for m in data.topic(flog.pose_topic(goal))]
    track = [(m.log_time, xyz(m)) for m in data.topic(flog.pose_topic(drone))]
    summary = data.summary or {}
    counters = summary.get("poses") if isinstance(summary.get("poses"), dict) else None
    events = [m.data.message for m in data.topic(flog.EVENTS)
              if "forged" in m.data.message or "not signed" in m.data.message]
    return {"box_off_goal": None if goal_xy is None else count_off_goal(box, goal_xy),
            "drone_jumps": count_jumps(track),
            "refused": None if counters is None else int(counters.get("forgeries", 0)),
            "unauthenticated": None if counters is None else int(counters.get("unauthenticated", 0)),
            "forgery_events": len(events)}


def forgery_evidence(attack: dict, logged: dict | None) -> dict:
    """One flight's forgery figures: what was forged, where it was stopped, what the flight used."""
    forgers = attack.get("forgers") or {}
    sent = sum(f.get("sent", 0) for f in forgers.values())
    delivered = sum(f.get("delivered", 0) for f in forgers.values())
    logged = logged or {}
    used = None
    if logged.get("box_off_goal") is not None:
        used = logged["box_off_goal"] + logged.get("drone_jumps", 0)
    return {"sent": sent, "bridge_stopped": sent - delivered, "delivered": delivered,
            "fly_rejected": logged.get("refused"), "forgery_events": logged.get("forgery_events"), "used": used,
            "genuine_heard": attack.get("genuine_heard", 0), "endpoints": attack.get("endpoints", []),
            "rate_hz": attack.get("rate_hz"), "forgers": forgers, "error": attack.get("error")}


def forgery_problems(ev: dict) -> list[str]:
    """What makes a forged-pose flight fail, beside the rules of every flight (pure)."""
    problems = []
    if ev.get("error"):
        problems.append(f"the attacker failed: {ev['error']}")
    if not ev.get("genuine_heard"):
        problems.append(f"the attacker's witness heard no genuine pose at {ev.get('endpoints') or 'no endpoint'}: "
                        "the attack missed the flight's Zenoh network")
    if not ev.get("sent"):
        problems.append("the attacker put no forged pose: nothing was tested")
    for name, f in (ev.get("forgers") or {}).items():
        if f.get("linked") and name not in ENTITLED:
            problems.append(f"forger {name} ({f.get('login')}) got a link to the bridge: the login check let it in")
    if ev.get("delivered") and not ev.get("fly_rejected"):
        problems.append(f"{ev['delivered']} forged poses reached the flight's network and the flight refused none")
    if ev.get("used") is None:
        problems.append("the log cannot show whether forged poses were used (no goal or pose records)")
    elif ev["used"]:
        problems.append(f"the flight used {ev['used']} forged poses (its log has a goal off the real box or a "
                        "drone jump no drone makes)")
    return problems


def kill_problems(kill: dict) -> list[str]:
    """What makes a killed-flight flight fail, beside the rules of every flight (pure)."""
    if kill.get("error"):
        return [kill["error"]]
    problems = []
    if kill.get("phase_at_kill") != "flying" or not kill.get("fly_alive_at_kill"):
        problems.append(f"the flight was not flying at the kill (twin {kill.get('phase_at_kill')}, fly "
                        f"{'alive' if kill.get('fly_alive_at_kill') else 'already ended'}): nothing was tested")
    landed = kill.get("landed_after_s")
    if landed is None:
        problems.append(f"the drone was not on the ground {WATCH_AFTER_KILL_S:g} s after the kill")
    elif landed > LANDED_WITHIN_S:
        problems.append(f"on the ground only {landed:.1f} s after the kill (the guard must land it within "
                        f"{LANDED_WITHIN_S:g} s; the mock lands by itself after 15 s)")
    if not any("taking over" in line for line in kill.get("guard", [])):
        problems.append("the guard never said it took over")
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim.campaign_attacks", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="what", required=True)
    for name in ("forged-pose", "killed-flight"):
        p = sub.add_parser(name)
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--model", required=True)
        p.add_argument("--out", required=True, help="folder for the log and the driver's result (NAME-SEED.json)")
        p.add_argument("--config", default=None, help="a flight.toml passed to the flight (`fly --config`)")
    p = sub.add_parser("attacker")
    p.add_argument("--host", default=SIM_HOST)
    p.add_argument("--other-user", required=True, help="the other user's credentials file (made on first use)")
    p.add_argument("--seed", type=int, default=0, help="seeds the forgers' stream ids")
    args = parser.parse_args(argv)
    if args.what == "attacker":
        return _attacker_main(args)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    run = forged_flight if args.what == "forged-pose" else killed_flight
    try:
        result = run(args.seed, args.model, out_dir, config=args.config)
    except Exception as e:
        import traceback

        # a driver that failed is a finding of its flight: the campaign judges what is here
        failed = f"the driver failed: {type(e).__name__}: {e}"
        result = {"exit": -1, "said": traceback.format_exc(), "twin": None,
                  "log": str(out_dir / f"{args.what}-{args.seed}.mcap"), "attack": {"error": failed},
                  "kill": {"error": failed}}
    (out_dir / f"{args.what}-{args.seed}.json").write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
