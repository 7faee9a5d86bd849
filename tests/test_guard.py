"""The guard: a separate process that lands the Tello when the flight process dies or stops sending.

Its decisions tick by tick (pure), the process against a stand-in Tello on a loopback UDP socket, and the
issue's probe: `kill -9` of a `fly --tello 127.0.0.N:PORT` flying a separately started `tello-npe twin --motive`
through a separately started `tello-npe bridge`; the twin's drone must land, not crash, within seconds.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from test_fly import open_arena
from tello_npe.flight.guard import AIR, EMERGENCY, GROUND, GuardConfig, GuardCore, GuardLink

ROOT = Path(__file__).resolve().parents[1]


# -- decisions ------------------------------------------------------------------------------------------------


def test_it_stays_silent_while_the_flight_beats():
    g = GuardCore(GuardConfig(), now=0.0)
    for k in range(100):
        g.heard(f"hb {AIR} FLYING", k * 0.05)
        assert g.tick(k * 0.05 + 0.01) == []
    assert not g.took_over and not g.done


def test_end_of_file_in_the_air_is_rc_0_then_land_until_ok():
    g = GuardCore(GuardConfig(), now=0.0)
    g.heard("hb air FLYING", 1.0)
    g.eof(1.2)
    assert g.took_over == "the flight process ended with the drone in the air (FLYING)"
    assert g.tick(1.2) == ["rc 0 0 0 0", "land"]  # the stop first: whatever the Tello hears first
    assert g.tick(1.25) == []
    assert g.tick(1.31) == ["rc 0 0 0 0"]
    sent = [d for k in range(1, 30) for d in g.tick(1.31 + 0.05 * k)]
    assert sent.count("land") == 1 and set(sent) == {"rc 0 0 0 0", "land"}
    g.reply("error not flying", 2.9)  # a retry while it lands: stop sending, wait for the first land's ok
    assert not g.done and g.tick(3.0) == [] and g.tick(4.5) == []
    g.reply("ok", 4.6)
    assert g.done and g.result == "the Tello answered ok to land 3.4 s after the takeover: landed"
    h = GuardCore(GuardConfig(confirm_wait=5.0), now=0.0)  # down already (or its ok lost): it says so and ends
    h.heard("hb air LANDING", 0.0)
    h.eof(0.1)
    h.tick(0.1)
    h.reply("error not flying", 0.2)
    assert h.tick(5.0) == [] and not h.done
    assert h.tick(5.3) == [] and h.done and "no ok came in 5 s" in h.result


def test_silence_in_the_air_is_a_stopped_flight():
    g = GuardCore(GuardConfig(silence=1.0), now=0.0)
    g.heard("hb air HOLDING", 2.0)
    assert g.tick(2.9) == []
    assert g.tick(3.2) == ["rc 0 0 0 0", "land"] and "no heartbeat for 1.2 s" in g.took_over
    g.heard("hb air FLYING", 3.1)  # it woke up: the guard lands anyway, the flight then sees it land
    g.reply("ok", 5.0)
    assert g.done and g.result.startswith("the Tello answered ok to land 1.8 s after the takeover: landed")


@pytest.mark.parametrize("lines, done", [
    ([], "nothing to do"),  # never a heartbeat: it died before it could fly
    ([f"hb {GROUND} PREFLIGHT"], "nothing to do"),
    ([f"hb {AIR} FLYING", f"end {GROUND} LANDED"], "nothing to do"),
])
def test_on_the_ground_it_does_nothing(lines, done):
    g = GuardCore(GuardConfig(), now=0.0)
    for k, line in enumerate(lines):
        g.heard(line, 0.1 * k)
    g.eof(1.0)
    assert g.done and done in g.result and not g.took_over and g.tick(5.0) == []


def test_a_flight_that_ends_in_the_air_is_landed_and_emergency_stands():
    g = GuardCore(GuardConfig(), now=0.0)
    g.heard(f"end {AIR} LANDED", 1.0)  # a landing the Tello never confirmed
    assert g.took_over and g.tick(1.0) == ["rc 0 0 0 0", "land"]
    e = GuardCore(GuardConfig(), now=0.0)
    e.heard(f"hb {EMERGENCY} EMERGENCY", 1.0)
    e.eof(1.1)
    assert [e.tick(1.1 + 0.01 * k) for k in range(5)] == [["emergency"]] * 3 + [[], []] and e.done


def test_it_gives_up_after_a_while():
    g = GuardCore(GuardConfig(give_up=3.0), now=0.0)
    g.heard("hb air FLYING", 0.0)
    g.eof(0.1)
    for k in range(1, 40):
        g.tick(0.1 * k)
    assert g.done and g.result.startswith("no answer to land in 3 s")


# -- the process ----------------------------------------------------------------------------------------------


class StandInTello:
    """A UDP socket on loopback that records datagrams and answers `land` with `ok` after `land_s`."""

    def __init__(self, host: str = "127.0.0.1", land_s: float = 0.3):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, 0))
        self.sock.settimeout(0.05)
        self.address = self.sock.getsockname()
        self.got: list[tuple[float, str, tuple]] = []
        self.land_s, self._stop = land_s, threading.Event()
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self):
        landing = None
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(2048)
                self.got.append((time.monotonic(), data.decode(), addr))
                if data == b"land" and landing is None:
                    landing = (time.monotonic() + self.land_s, addr)
            except socket.timeout:
                pass
            except OSError:  # closed
                return
            if landing is not None and time.monotonic() >= landing[0]:
                self.sock.sendto(b"ok", landing[1])
                landing = (float("inf"), None)

    def close(self):
        self._stop.set()
        time.sleep(0.1)
        self.sock.close()


def test_the_guard_process_lands_a_tello_when_its_flight_is_killed():
    """A stand-in flight (a child that starts the guard and beats 'air' at 30 Hz) killed with SIGKILL: within a
    few hundred ms the stand-in Tello hears rc 0 0 0 0 then land, from the guard's own port, and its `ok` ends
    the guard. Nothing reaches the Tello while the flight beats."""
    tello = StandInTello()
    host, port = tello.address
    flight = subprocess.Popen([sys.executable, "-c", (
        "import sys, time\n"
        "from tello_npe.flight.guard import GuardLink\n"
        f"g = GuardLink.start({host!r}, {port})\n"
        "print('guarded', g.proc.pid, flush=True)\n"
        "while True:\n"
        "    g.beat('air', 'FLYING'); time.sleep(1 / 30)\n")],
        cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True)
    try:
        line = flight.stdout.readline()
        assert line.startswith("guarded"), flight.stderr.read()
        guard_pid = int(line.split()[1])
        time.sleep(1.5)
        assert tello.got == []  # silent while the flight lives
        t_kill = time.monotonic()
        flight.send_signal(signal.SIGKILL)
        flight.wait(5)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and not any(d == "land" for _, d, _ in tello.got):
            time.sleep(0.02)
        got = [d for _, d, _ in tello.got]
        assert got[:2] == ["rc 0 0 0 0", "land"], got
        first = tello.got[0][0] - t_kill
        assert first < 0.5, first
        assert tello.got[0][2][1] not in (8889, port)  # its own socket
        err = flight.stderr.read()  # the guard writes to the stderr it inherited, then exits
        assert "taking over: the flight process ended with the drone in the air (FLYING)" in err
        assert "the Tello answered ok to land" in err, err
        with pytest.raises(ProcessLookupError):
            for _ in range(100):
                os.kill(guard_pid, 0)
                time.sleep(0.05)
    finally:
        if flight.poll() is None:
            flight.kill()
        tello.close()


def test_the_flights_end_of_the_pipe_never_blocks_and_a_normal_end_is_quiet():
    tello = StandInTello()
    g = GuardLink.start(*tello.address)
    t0 = time.perf_counter()
    for _ in range(2000):
        g.beat(AIR, "FLYING")
    assert time.perf_counter() - t0 < 0.5
    g.end(GROUND, "LANDED")
    assert g.proc.wait(5) == 0 and tello.got == [] and g.took_over is None
    tello.close()


def test_tello_npe_guard_is_a_subcommand():
    p = subprocess.run([sys.executable, "-m", "tello_npe.cli", "guard", "--help"], cwd=ROOT, capture_output=True,
                       text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert p.returncode == 0 and "--tello" in p.stdout and "--silence" in p.stdout


def test_the_guard_imports_nothing_heavy():
    code = ("import sys, tello_npe.flight.guard\n"
            "heavy = [m for m in ('torch', 'pybullet', 'numpy', 'djitellopy', 'onnxruntime', 'sim') if m in sys.modules]\n"
            "print(heavy)")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert p.stdout.strip() == "[]", p.stderr


# -- kill -9 of a real flight against a separately started twin and bridge ------------------------------------


def _netns_ok() -> bool:
    if not shutil.which("unshare") or not shutil.which("ip"):
        return False
    return subprocess.run(["unshare", "-rn", "sh", "-c", "ip link set lo up"], capture_output=True).returncode == 0


OPEN_ARENA = open_arena(jitter=0.0)

TELLO = ("127.0.0.7", 9889)


def kill_scenario(work: str, guard: bool = True) -> dict:
    """In one network namespace (or the host's): twin + Motive, bridge, fly; SIGKILL fly once it flies; watch the
    twin's drone through the bridge's poses (Motive streams the twin's own positions) until it stands.
    `guard=False` flies `--no-guard`: what the kill did before."""
    from mocap.pose_source import PoseSource
    from tello_npe.flight.log import FlightLogError, read_flight_log

    work = Path(work)
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    cli = [sys.executable, "-m", "tello_npe.cli"]
    procs, out = [], {}
    twin = subprocess.Popen([*cli, "twin", "--arena", str(work / "open.toml"), "--tello", f"{TELLO[0]}:{TELLO[1]}",
                             "--motive", "--verbose"], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    procs.append(twin)
    twin_lines: list[tuple[float, str]] = []

    def read(proc, into):
        for line in proc.stdout:
            into.append((time.monotonic(), line.rstrip()))

    threading.Thread(target=read, args=(twin, twin_lines), daemon=True).start()
    try:
        deadline = time.monotonic() + 60
        while not any("Ctrl-C stops" in l for _, l in twin_lines):
            assert twin.poll() is None and time.monotonic() < deadline, twin_lines[-20:]
            time.sleep(0.1)
        bridge = subprocess.Popen([*cli, "bridge", "--server", "127.0.0.1", "--quiet"], cwd=ROOT, env=env,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        procs.append(bridge)
        source = PoseSource("loopback")
        assert source.wait_for("tello1", 20.0) is not None, "no pose from the bridge"
        log_path = work / "killed.mcap"
        fly = subprocess.Popen([*cli, "fly", "--tello", f"{TELLO[0]}:{TELLO[1]}", "--arena", str(work / "open.toml"),
                                "--goal=3.0,0.0", "--model", str(work / "seeker.onnx"), "--quiet", "--log",
                                str(log_path), *([] if guard else ["--no-guard"])], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
        procs.append(fly)
        fly_err: list[tuple[float, str]] = []
        threading.Thread(target=lambda: [fly_err.append((time.monotonic(), l.rstrip())) for l in fly.stderr],
                         daemon=True).start()
        deadline = time.monotonic() + 60
        while True:
            assert fly.poll() is None, fly_err[-20:]
            assert time.monotonic() < deadline, "never FLYING"
            try:
                if log_path.exists() and any(m.data.get("state") == "FLYING" for m in
                                             read_flight_log(log_path, topics={"/supervisor"}).topic("/supervisor")):
                    break
            except FlightLogError:
                pass
            time.sleep(0.2)
        time.sleep(1.5)  # flying at speed towards the goal
        before = source.latest("tello1")
        t_kill = time.monotonic()
        os.kill(fly.pid, signal.SIGKILL)
        fly.wait(5)
        heights: list[tuple[float, float]] = []
        landed_at = None
        while time.monotonic() - t_kill < 15.0:
            p = source.latest("tello1")
            if p is not None:
                heights.append((time.monotonic() - t_kill, float(p.position[2])))
                if landed_at is None and p.position[2] < 0.02:
                    landed_at = heights[-1][0]
                if landed_at is not None and heights[-1][0] - landed_at > 1.0:
                    break
            time.sleep(0.01)
        time.sleep(1.0)  # the guard's last words
        # descent over at least 0.3 s of the reader's clock: a pose delivered late and the next on time would make
        # a 50 ms window read a 0.5 m/s landing as 1 m/s; a fall from 1 m (2.2 m/s on average) still reads as one
        rates = []
        for i, (t0, z0) in enumerate(heights):
            later = next(((t1, z1) for t1, z1 in heights[i + 1:] if t1 - t0 >= 0.3), None)
            if later is not None:
                rates.append((z0 - later[1]) / (later[0] - t0))
        out = {"flying_at": [round(float(v), 3) for v in before.position], "landed_after_s": landed_at,
               "last_position": [round(float(v), 3) for v in source.latest("tello1").position],
               "max_descent_m_s": max(rates) if rates else None, "final_z": heights[-1][1] if heights else None,
               "guard": [l for t, l in fly_err if "guard" in l],
               "twin_events": [l for t, l in twin_lines if t > t_kill and "mock Tello" in l]}
        source.close()
        return out
    finally:
        for proc in reversed(procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT if proc is twin else signal.SIGTERM)
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    proc.kill()


@pytest.mark.slow
def test_kill_9_of_a_flight_lands_the_twin_not_crashes_it(tmp_path):
    """The issue's probe. Without the guard the killed flight leaves its last rc in force: the twin flies on at
    up to 1 m/s until the mock's 15 s auto-land (or into the wall). With it: rc 0 0 0 0 at once, then land;
    the twin's drone descends at the landing speed (no fall) and stands within a few seconds."""
    from tello_npe.flight.reference_policy import build

    build(tmp_path / "seeker.onnx")
    (tmp_path / "open.toml").write_text(OPEN_ARENA)
    code = f"import sys, json; sys.path.insert(0, {str(ROOT / 'tests')!r}); import test_guard; " \
           f"print('RESULT ' + json.dumps(test_guard.kill_scenario({str(tmp_path)!r})))"
    cmd = [sys.executable, "-c", code]
    if _netns_ok():
        cmd = ["unshare", "-rn", "sh", "-c", 'ip link set lo up && exec "$@"', "sh", *cmd]
    else:
        from sim.ports import wait_for_djitellopy_ports

        if wait_for_djitellopy_ports(60.0):
            pytest.skip("djitellopy's UDP ports are held by another process")
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=240,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)))
    line = next((l for l in p.stdout.splitlines() if l.startswith("RESULT ")), None)
    assert line, p.stdout[-3000:] + p.stderr[-3000:]
    r = json.loads(line[len("RESULT "):])
    assert r["flying_at"][2] > 0.5, r  # it was in the air when killed
    assert r["landed_after_s"] is not None and r["landed_after_s"] < 5.0, r
    assert r["max_descent_m_s"] < 1.0, r  # a landing (0.5 m/s), not a fall
    assert abs(r["last_position"][0] - r["flying_at"][0]) < 0.6, r  # stopped where it was (0.2 m of braking)
    assert any("taking over: the flight process ended with the drone in the air" in l for l in r["guard"]), r
    assert any("the Tello answered ok to land" in l for l in r["guard"]), r  # the mock says ok only once landed


# -- the flight's side -----------------------------------------------------------------------------------------


class FakeGuard:
    def __init__(self):
        self.beats: list[tuple[str, str]] = []
        self.ended: tuple[str, str] | None = None
        self.took_over = None

    def beat(self, mode, state):
        self.beats.append((mode, state))

    def end(self, mode, state):
        self.ended = (mode, state)


def _stand_in_flight(tmp_path, guard, motive_kw=None):
    from test_fly_loop import _flight

    return _flight(tmp_path, motive_kw or {}, guard=guard)


def test_the_flight_beats_its_mode_every_tick_and_ends_on_the_ground(tmp_path):
    guard = FakeGuard()
    flight, drone, stop = _stand_in_flight(tmp_path, guard)
    try:
        assert flight.run() == 0
    finally:
        stop.set()
    modes = [m for m, _ in guard.beats]
    assert AIR in modes and len(guard.beats) > 100
    first_air = modes.index(AIR)
    assert set(modes[:first_air]) <= {GROUND} and guard.beats[first_air][1] == "TAKING_OFF"
    assert set(modes[first_air:-1]) == {AIR} and guard.beats[-1] == (GROUND, "LANDED")
    assert guard.ended == (GROUND, "LANDED")  # the Tello confirmed: nothing left for the guard


def test_a_flight_whose_guard_took_over_lands(tmp_path):
    guard = FakeGuard()
    flight, drone, stop = _stand_in_flight(tmp_path, guard)
    original = flight.supervisor.step

    def step(x):
        if flight.supervisor.state.value == "FLYING" and len(guard.beats) > 150:
            guard.took_over = "no heartbeat for 1.2 s"
        return original(x)

    flight.supervisor.step = step
    try:
        assert flight.run() == 1
    finally:
        stop.set()
    assert str(flight.supervisor.outcome) == "aborted: exception: the guard took over (no heartbeat for 1.2 s)"
    assert drone.sent[-1] == ("land",) and drone.sent[-2] == ("rc", 0, 0, 0, 0)
