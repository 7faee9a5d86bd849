"""The Tello through djitellopy 2.5.0, with its quirks handled at this one edge (REFERENCE.md §3).

- Frames: djitellopy's `BackgroundFrameRead` only offers "the newest frame"
  to poll. The flight must be driven by arriving frames, so the reader's
  `frame` setter (called by its decoder thread for every decoded frame) is
  extended to call `on_frame(rgb, t_available)`: the loop wakes on a frame,
  not on a timer.
- State: djitellopy keeps the newest state packet as a fresh dict per packet
  in a module-wide table, with no timestamp. `poll_state` notices a new dict
  and stamps it, which gives the age of the Tello state.
- Replies are matched first-in first-out and control commands block
  (polling every 0.1 s): takeoff and land therefore run on a worker thread,
  never in the loop; `Tello(retry_count=1)` so nothing is retried behind
  the supervisor's back.
- rc: sent with `send_command_without_return`, not `send_rc_control`, whose
  1 ms rate limit would silently drop a hover right after an rc.
- Landing, "keep trying": the supervisor asks for a land every second until
  the Tello confirms it (its `ok`, or its own state on the ground; never the
  pose alone, which a fall satisfies too), each after an `rc 0 0 0 0`. While
  a land command waits for its reply, each new request sends the datagram
  again: a command lost on the link is not waited for 12 s. A drone already
  landing answers `error not flying` to the extra ones, which is harmless;
  the replies are kept in `land_replies`.
- A command stays in force: the Tello flies its last rc until it hears
  another command, and lands by itself only `AUTO_LAND_S` after the last one.
  The flight's supervisor clamps every rc so that, held `RC_HOLD_S`, it stays
  inside the geofence and off every known obstacle (docs/flight.md).
- The Tello answers whoever sent the last command: the guard process
  (`tello_npe.flight.guard`), which lands the drone when this process dies,
  sends from its own socket only once this one is gone or silent.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from typing import Callable

import numpy as np

log = logging.getLogger("tello_npe.flight")

TELLO_HOST, TELLO_PORT = "192.168.10.1", 8889

AUTO_LAND_S = 15.0
"""s: the Tello lands by itself after this long without a command (SDK 2.0); until then it flies its last rc."""
LINK_OUTAGE_S = 5.0
"""s: the link outage a flight is built to ride out without leaving the geofence or touching a known obstacle
(the mock's `link-loss` profile is one: 5 s). A longer one ends in the Tello's own auto-land, AUTO_LAND_S after
the last command it heard; no speed that flies the policy is safe for all of that (1 m/s for 15 s is twice the
lab), so the rule covers this much and says so."""
STOP_S = 1.0
"""s: what it takes the Tello to stop once it hears rc 0 0 0 0 again (its velocity lag is about 0.25 s, 0.75 s to
reach a speed), with a tick's wait for that datagram."""
RC_HOLD_S = LINK_OUTAGE_S + STOP_S
"""s: how long the flight assumes a command may stay in force with nothing after it (`Supervisor.hold_horizon`)."""


def parse_address(text: str) -> tuple[str, int]:
    """HOST[:PORT] (default port 8889)."""
    host, _, port = str(text).partition(":")
    if not host:
        raise ValueError(f"--tello {text!r}: expected HOST[:PORT]")
    try:
        number = int(port) if port else TELLO_PORT
    except ValueError:
        raise ValueError(f"--tello {text!r}: port {port!r} is not a number") from None
    if not 0 < number < 65536:
        raise ValueError(f"--tello {text!r}: port {number} out of range")
    return host, number


def _notifying(base):
    """A subclass of djitellopy's frame reader whose `frame` setter also calls `_on_frame`."""

    class NotifyingFrameRead(base):
        @property
        def frame(self):
            return base.frame.fget(self)

        @frame.setter
        def frame(self, value):
            base.frame.fset(self, value)
            callback = self.__dict__.get("_on_frame")
            if callback is not None:
                callback(value, time.perf_counter())

    return NotifyingFrameRead


class TelloLink:
    """One Tello, its video, state and commands. Thread-safe where the loop needs it to be."""

    def __init__(self, host: str, port: int, on_frame: Callable[[np.ndarray, float], None],
                 takeoff_timeout: float = 15.0, land_wait: float = 12.0):
        from djitellopy import Tello

        Tello.LOGGER.setLevel(logging.WARNING)  # it logs every command at INFO
        self.host, self.port = host, port
        self.on_frame = on_frame
        self.takeoff_timeout, self.land_wait = takeoff_timeout, land_wait
        self.tello = Tello(host=host, retry_count=1)
        self.tello.address = (host, port)  # djitellopy always addresses port 8889; a mock may listen elsewhere
        self.video_error: str | None = None
        self.takeoff_result: str | None = None
        self.land_confirmed = False
        self.land_replies: list[str] = []  # what the Tello answered to land commands, in order
        self.commands_sent = 0
        self._state_obj = None
        self._state_time: float | None = None
        self._reader = None
        self._opener: threading.Thread | None = None
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._busy: str | None = None
        self._worker = threading.Thread(target=self._work, name="tello-commands", daemon=True)
        self._worker.start()

    # -- setup --------------------------------------------------------------------------------------

    def connect(self) -> None:
        """`command`, wait for a first state packet, `streamon`; raises djitellopy's TelloException."""
        self.tello.connect()
        self.tello.streamon()

    def start_video(self) -> None:
        """Open djitellopy's frame reader on a thread (its open probes the stream for a few seconds)."""
        self._opener = threading.Thread(target=self._open_video, name="tello-video-open", daemon=True)
        self._opener.start()

    def _open_video(self) -> None:
        from djitellopy.tello import BackgroundFrameRead

        try:
            reader = self.tello.get_frame_read()
            reader.__class__ = _notifying(BackgroundFrameRead)
            reader._on_frame = self.on_frame
            self._reader = reader
        except Exception as e:  # TelloException, av errors
            self.video_error = f"{type(e).__name__}: {e}"
            log.warning("video: %s", self.video_error)

    # -- state ----------------------------------------------------------------------------------------

    def poll_state(self, now: float) -> tuple[dict | None, float | None, bool]:
        """(newest state fields, their age in s, whether they are new since the last poll)."""
        try:
            state = self.tello.get_current_state()
        except KeyError:  # the module-wide entry is gone (end())
            state = None
        new = bool(state) and state is not self._state_obj
        if new:
            self._state_obj, self._state_time = state, now
        age = None if self._state_time is None else now - self._state_time
        return (self._state_obj or None), age, new

    # -- commands -------------------------------------------------------------------------------------

    def send_rc(self, a: int, b: int, c: int, d: int) -> None:
        self.tello.send_command_without_return(f"rc {int(a)} {int(b)} {int(c)} {int(d)}")
        self.commands_sent += 1

    def request_takeoff(self) -> None:
        if self._busy is None and self.takeoff_result is None:
            self._busy = "takeoff"
            self._jobs.put("takeoff")

    def request_land(self) -> None:
        """Land; called again by the supervisor every `land_retry` s until the landing is confirmed."""
        if self.land_confirmed:
            return
        if self._busy is None:
            self._busy = "land"
            self._jobs.put("land")
        else:  # a land (or the takeoff) is waiting for its reply: the datagram may have been lost, send again
            self.tello.send_command_without_return("land")

    def land_now(self) -> None:
        """A bare `land` datagram, for when nothing else works."""
        self.tello.send_command_without_return("land")

    def emergency(self) -> None:
        self.tello.send_command_without_return("emergency")

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            try:
                if job == "takeoff":
                    reply = self.tello.send_command_with_return("takeoff", timeout=int(math.ceil(self.takeoff_timeout)))
                    self.takeoff_result = "ok" if reply.strip().lower() == "ok" else (reply or "no reply")
                    if self.takeoff_result == "ok":
                        self.tello.is_flying = True
                elif job == "land":
                    reply = self.tello.send_command_with_return("land", timeout=int(math.ceil(self.land_wait)))
                    self.land_replies.append(reply.strip())
                    if reply.strip().lower() == "ok":
                        self.land_confirmed = True
                        self.tello.is_flying = False
                    else:
                        log.info("land: %s", reply)
            except Exception as e:  # never let the worker die
                log.warning("%s: %s", job, e)
                if job == "takeoff":
                    self.takeoff_result = f"{type(e).__name__}: {e}"
            finally:
                self._busy = None

    # -- teardown -------------------------------------------------------------------------------------

    def close(self) -> None:
        """Stop the frame reader and the worker; never land from here (the supervisor did that)."""
        self._jobs.put(None)
        if self._opener is not None:  # never leave PyAV half-way through opening the stream
            self._opener.join(timeout=8.0)
        reader = self._reader
        if reader is not None:
            reader._on_frame = None
            reader.stopped = True  # the decoder thread ends after its next frame
            worker = getattr(reader, "worker", None)
            if worker is not None and worker.is_alive():
                worker.join(timeout=1.0)
        # djitellopy's end()/__del__ would land (blocking ~21 s with no drone) and streamoff
        self.tello.is_flying = False
        self.tello.stream_on = False
