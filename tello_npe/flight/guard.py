"""`tello-npe guard`: a separate process that lands the Tello when the flight process dies or stops sending.

A Tello flies its last rc until it hears another command, and lands by itself only 15 s after the last
one: a flight process killed (SIGKILL, out of memory, a closed terminal) or hung mid-flight leaves the drone
flying its last velocity for up to 15 s. The supervisor cannot help from inside that process, so `fly` starts
this guard as a child in its own session (a Ctrl-C or a closed terminal does not reach it) before takeoff,
and refuses to take off without it (`--no-guard` flies without one).

Heartbeats come over a pipe, the guard's stdin, one line per tick of the flight loop, written right after
the supervisor decided and before the command goes out:

    hb MODE STATE      MODE: air (taking off, flying, holding, landing, or a landing the Tello never
                       confirmed), ground (before takeoff, landed, crashed) or emergency; STATE: the
                       supervisor's state, for the guard's messages
    end MODE STATE     the flight is over (sent on the way out, whatever ended it)

It takes over when the last mode was `air` and the flight process is gone (end of file on the pipe: the
kernel closes it when the process dies, however it dies), stopped sending (no heartbeat for `--silence`,
1 s: a hung loop), or ended with the drone maybe in the air. Then, from its own UDP socket (never
djitellopy's 8889, which the flight holds), it sends `rc 0 0 0 0` at once and every 0.1 s, and `land` every
second, until the Tello answers `ok` (landed), for at most `--give-up` s (20 s; the Tello's own auto-land
comes 15 s after its last command). An `error not flying` (a retry answered while it lands, or a drone
already down) stops the sending; it then waits up to 10 s for the first land's `ok`. A Tello
answers whoever sent the command, so its replies come to the guard's socket. The last mode `emergency`:
it sends `emergency` three times (the operator's order stands). The last mode `ground`, or no heartbeat
ever: it exits quietly.

It prints `ready` on stdout once its socket is open, and `takeover REASON` when it acts (the flight, if
still alive, then lands too). Messages go to stderr, prefixed `tello-npe guard:`. Standard library only:
no torch, PyBullet, numpy or djitellopy, so it starts in a few tens of milliseconds.

The decisions are `GuardCore`'s, pure (time is an argument); `serve` does the I/O; `GuardLink` is the
flight's end of the pipe.
"""

from __future__ import annotations

import argparse
import os
import queue
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass

AIR, GROUND, EMERGENCY = "air", "ground", "emergency"
MODES = (AIR, GROUND, EMERGENCY)


@dataclass(frozen=True)
class GuardConfig:
    silence: float = 1.0
    """s without a heartbeat after which a flight in the air counts as stopped (the loop ticks at least 20 Hz)."""
    stop_interval: float = 0.1
    """s between the rc 0 0 0 0 datagrams while landing."""
    land_retry: float = 1.0
    """s between land commands (each after an rc 0 0 0 0), as the supervisor's `land_retry`."""
    give_up: float = 20.0
    """s after taking over without an answer: stop sending (the Tello lands by itself 15 s after its last command)."""
    confirm_wait: float = 10.0
    """s to wait for the `ok` of the first land after a retry was answered `error not flying` (it is landing)."""


class GuardCore:
    """What the guard does, tick by tick. Pure: feed it lines, end of file, replies and times."""

    def __init__(self, config: GuardConfig = GuardConfig(), now: float = 0.0):
        self.config = config
        self.mode: str | None = None  # the last heartbeat's
        self.state = ""
        self.last_heard = now
        self.took_over: str | None = None  # why it acted
        self.since: float | None = None  # when it took over
        self.done = False
        self.result = ""
        self.replies: list[str] = []
        self._last_stop = self._last_land = -1e18
        self._emergency_left = 0
        self.not_flying: float | None = None  # when the Tello first said `not flying` (landing, or down)

    # -- inputs ---------------------------------------------------------------------------------------

    def heard(self, line: str, now: float) -> None:
        """One line from the flight: `hb MODE STATE` or `end MODE STATE` (anything else is ignored)."""
        parts = line.split()
        if len(parts) < 2 or parts[0] not in ("hb", "end") or parts[1] not in MODES or self.took_over or self.done:
            return
        self.mode, self.state, self.last_heard = parts[1], " ".join(parts[2:]), now
        if parts[0] == "end":
            self._flight_gone(now, f"the flight ended with the drone {self._where()}")

    def eof(self, now: float) -> None:
        """The pipe closed: the flight process is gone (or closed it without an `end`)."""
        if not (self.took_over or self.done):
            self._flight_gone(now, f"the flight process ended with the drone {self._where()}")

    def reply(self, text: str, now: float) -> None:
        """A datagram from the Tello (the answer to one of the guard's lands)."""
        text = text.strip()
        if not self.took_over or self.done or not text:
            return
        self.replies.append(text)
        low = text.lower()
        if low == "ok":
            self._finish(f"the Tello answered ok to land {now - self.since:.1f} s after the takeover: landed")
        elif "not flying" in low and self.not_flying is None:  # landing already: stop sending, wait for its ok
            self.not_flying = now

    # -- outputs --------------------------------------------------------------------------------------

    def tick(self, now: float) -> list[str]:
        """The datagrams to send now."""
        if self.done:
            return []
        if self.took_over is None:
            if self.mode == AIR and now - self.last_heard > self.config.silence:
                self._take_over(now, f"no heartbeat for {now - self.last_heard:.1f} s with the drone "
                                     f"{self._where()}: the flight stopped sending")
            elif self.mode == EMERGENCY and now - self.last_heard > self.config.silence:
                self._flight_gone(now, "no heartbeat in emergency")
            else:
                return []
        if self._emergency_left:
            self._emergency_left -= 1
            if not self._emergency_left:
                self._finish("emergency sent (motors off)")
            return ["emergency"]
        if self.not_flying is not None:
            if now - self.not_flying > self.config.confirm_wait:
                self._finish(f"the Tello answered 'not flying' {self.not_flying - self.since:.1f} s after the "
                             f"takeover (landing, or on the ground), and no ok came in {self.config.confirm_wait:.0f} s")
            return []
        if now - self.since > self.config.give_up:
            self._finish(f"no answer to land in {self.config.give_up:.0f} s: stopped sending (the Tello lands by "
                         "itself 15 s after its last command)")
            return []
        out = []
        if now - self._last_land >= self.config.land_retry:
            self._last_land = self._last_stop = now
            out = ["rc 0 0 0 0", "land"]
        elif now - self._last_stop >= self.config.stop_interval:
            self._last_stop = now
            out = ["rc 0 0 0 0"]
        return out

    # -- helpers --------------------------------------------------------------------------------------

    def _where(self) -> str:
        if self.mode is None:
            return "never reported (no heartbeat)"
        return {AIR: "in the air", GROUND: "on the ground", EMERGENCY: "in emergency"}[self.mode] + \
            (f" ({self.state})" if self.state else "")

    def _flight_gone(self, now: float, why: str) -> None:
        if self.mode == AIR:
            self._take_over(now, why)
        elif self.mode == EMERGENCY:
            self.took_over, self.since, self._emergency_left = why, now, 3
        else:
            self._finish(f"{why}: nothing to do")

    def _take_over(self, now: float, why: str) -> None:
        self.took_over, self.since = why, now

    def _finish(self, result: str) -> None:
        self.done, self.result = True, result


# -- the process --------------------------------------------------------------------------------------


def _say(text: str) -> None:
    print(f"tello-npe guard: {text}", file=sys.stderr, flush=True)


def serve(host: str, port: int, config: GuardConfig = GuardConfig(), lines=None, out=None) -> int:
    """Watch the heartbeats on `lines` (default stdin) and land the Tello at host:port when they stop.

    Returns 0 when it had nothing to do or the Tello confirmed, 1 when it gave up, 2 when it could not start."""
    out = out or sys.stdout
    try:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("", 0))  # any port but djitellopy's 8889: the Tello answers whoever sent the command
        sock.setblocking(False)
    except OSError as e:
        _say(f"cannot open a UDP socket: {e}")
        return 2
    heard: queue.SimpleQueue = queue.SimpleQueue()

    def read() -> None:
        try:
            if lines is not None:
                for raw in lines:
                    heard.put(raw.decode("utf-8", "replace") if isinstance(raw, bytes) else raw)
            else:  # the raw descriptor, not sys.stdin: a thread blocked in a buffered read at exit aborts Python
                pending = b""
                while True:
                    chunk = os.read(0, 4096)
                    if not chunk:
                        break
                    pending += chunk
                    *complete, pending = pending.split(b"\n")
                    for raw in complete:
                        heard.put(raw.decode("utf-8", "replace"))
        except (OSError, ValueError):
            pass
        heard.put(None)

    threading.Thread(target=read, name="guard-heartbeats", daemon=True).start()
    core = GuardCore(config, time.monotonic())
    print("ready", file=out, flush=True)
    announced = False
    try:
        while not core.done:
            try:
                item = heard.get(timeout=0.02)
            except queue.Empty:
                item = ""
            now = time.monotonic()
            while True:
                if item is None:
                    core.eof(now)
                elif item:
                    core.heard(item, now)
                try:
                    item = heard.get_nowait()
                except queue.Empty:
                    break
            while True:
                try:
                    data, _ = sock.recvfrom(2048)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:  # ECONNREFUSED from an earlier send, on loopback
                    continue
                core.reply(data.decode("utf-8", "replace"), now)
            if core.took_over and not announced:
                announced = True
                _say(f"taking over: {core.took_over}; rc 0 0 0 0 and land to {host}:{port}")
                try:
                    print(f"takeover {core.took_over}", file=out, flush=True)
                except (OSError, ValueError):  # the flight is gone: nobody reads; no error at exit either
                    if out is sys.stdout:
                        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            for datagram in core.tick(now):
                try:
                    sock.sendto(datagram.encode("ascii"), (host, port))
                except OSError as e:
                    _say(f"send {datagram!r}: {e}")
    finally:
        sock.close()
    if core.took_over:
        _say(core.result)
    return 1 if core.took_over and core.result.startswith("no answer") else 0


# -- the flight's end of the pipe ---------------------------------------------------------------------


class GuardLink:
    """The guard process as the flight sees it: `beat(mode, state)` every tick, `end(mode, state)` at the end."""

    def __init__(self, proc: subprocess.Popen):
        self.proc = proc
        self.took_over: str | None = None
        self.gone = False
        self._fd = proc.stdin.fileno()
        os.set_blocking(self._fd, False)  # a guard that stops reading must never block the flight loop
        self._ready = threading.Event()
        threading.Thread(target=self._read, name="guard-notices", daemon=True).start()

    @classmethod
    def start(cls, host: str, port: int, config: GuardConfig = GuardConfig(), timeout: float = 10.0) -> "GuardLink":
        """Start `python -m tello_npe.flight.guard` in its own session and wait for its `ready`."""
        cmd = [sys.executable, "-m", "tello_npe.flight.guard", "--tello", f"{host}:{port}",
               "--silence", repr(config.silence), "--give-up", repr(config.give_up)]
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, start_new_session=True,
                                env=_child_env())
        link = cls(proc)
        if not link._ready.wait(timeout):
            link.close()
            raise RuntimeError(f"the guard did not start within {timeout:.0f} s (exit status {proc.poll()})")
        return link

    def _read(self) -> None:
        for raw in self.proc.stdout:
            line = raw.decode("utf-8", "replace").strip()
            if line == "ready":
                self._ready.set()
            elif line.startswith("takeover"):
                self.took_over = line[len("takeover"):].strip() or "the guard took over"
        self.gone = True
        self._ready.set()

    def _write(self, text: str) -> None:
        if self.gone:
            return
        try:
            os.write(self._fd, text.encode("ascii", "replace"))
        except BlockingIOError:  # the pipe is full: the guard is not reading; this beat is lost
            pass
        except OSError:  # BrokenPipeError: the guard is gone
            self.gone = True

    def beat(self, mode: str, state: str) -> None:
        self._write(f"hb {mode} {state}\n")

    def end(self, mode: str, state: str, wait: float = 0.5) -> None:
        """The flight is over: tell the guard, close the pipe. With the drone maybe in the air it takes over."""
        self._write(f"end {mode} {state}\n")
        self.close(wait if mode == GROUND else 0.0)

    def close(self, wait: float = 0.0) -> None:
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        if wait > 0:
            try:
                self.proc.wait(wait)
            except subprocess.TimeoutExpired:
                pass


def _child_env() -> dict:
    """The guard imports only this package's `tello_npe.flight.guard`: make sure it finds this checkout."""
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    path = os.environ.get("PYTHONPATH", "")
    return dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (root, path) if p))


# -- CLI ----------------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tello", required=True, metavar="HOST[:PORT]",
                        help="the Tello's address (the flight's --tello; port default 8889)")
    parser.add_argument("--silence", type=float, default=GuardConfig.silence, metavar="S",
                        help="take over after this long without a heartbeat while in the air (default 1 s)")
    parser.add_argument("--give-up", type=float, default=GuardConfig.give_up, metavar="S",
                        help="stop sending this long after taking over without an answer (default 20 s)")


def run(args: argparse.Namespace) -> int:
    host, _, port = str(args.tello).partition(":")
    try:
        number = int(port) if port else 8889
    except ValueError:
        print(f"tello-npe guard: --tello {args.tello!r}: the port must be a number", file=sys.stderr)
        return 2
    if not host or not 0 < number < 65536 or not args.silence > 0 or not args.give_up > 0:
        print(f"tello-npe guard: --tello {args.tello!r}, --silence and --give-up must be usable", file=sys.stderr)
        return 2
    return serve(host, number, GuardConfig(silence=float(args.silence), give_up=float(args.give_up)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tello-npe guard", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    code = main()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # nobody reads any more
            pass
    os._exit(code)  # nothing left to clean up; never wait on the heartbeat reader
