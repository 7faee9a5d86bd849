"""The Tello through djitellopy 2.5.0, with its quirks handled at this one edge (REFERENCE.md §3).

- Frames: djitellopy's `BackgroundFrameRead` only offers "the newest frame"
  to poll. The flight must be driven by arriving frames, so the reader's
  `frame` setter (called by its decoder thread for every decoded frame) is
  extended to call `on_frame(rgb, t_available)`: the loop wakes on a frame,
  not on a timer. Its decoder turns each frame into RGB through a PIL image
  (`np.array(frame.to_image())`: four copies of 2 MB at 960x720, 30 M
  instructions and 3.5-10 ms of CPU a frame on a busy 2-core machine, most of
  it C copies that hold the GIL the loop waits for); ours takes PyAV's
  `to_ndarray(format="rgb24")`, the same pixels from the same conversion
  without the copies (3.2 M instructions, 0.2 ms).
- State: djitellopy keeps the newest state packet as a fresh dict per packet
  in a module-wide table, with no timestamp. `poll_state` notices a new dict
  and stamps it, which gives the age of the Tello state. It reads the table
  itself: every djitellopy method goes through a type-checking wrapper
  (`enforce_types`) that costs more than what it wraps, at every tick.
- Replies are matched first-in first-out and control commands block
  (polling every 0.1 s): takeoff and land therefore run on a worker thread,
  never in the loop; `Tello(retry_count=1)` so nothing is retried behind
  the supervisor's back.
- rc: sent as djitellopy's `send_command_without_return` sends it (its one
  module-wide socket, to the drone's address), not with `send_rc_control`,
  whose 1 ms rate limit would silently drop a hover right after an rc; and
  straight on that socket, without the method's type-checking wrapper and
  its log line formatted for a logger that drops it (the rc is on the
  decision's critical path).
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
"""s: the link outage a flight is built to ride out by default without leaving the geofence or touching a known
obstacle (the mock's `link-loss` profile is one: 5 s; a flight.toml's `[supervisor] link_outage` sets another).
A longer one ends in the Tello's own auto-land, AUTO_LAND_S after the last command it heard; no speed that flies
the policy is safe for all of that (1 m/s for 15 s is twice the lab), so the rule covers this much and says so."""
STOP_S = 1.0
"""s: what it takes the Tello to stop once it hears rc 0 0 0 0 again (its velocity lag is about 0.25 s, 0.75 s to
reach a speed), with a tick's wait for that datagram."""


def rc_hold_seconds(link_outage: float) -> float:
    """s: how long the flight assumes a command may stay in force with nothing after it (`Supervisor.hold_horizon`),
    for a link outage of `link_outage` seconds: the outage, then the stop."""
    return float(link_outage) + STOP_S


RC_HOLD_S = rc_hold_seconds(LINK_OUTAGE_S)
"""s: the default's hold (`[supervisor] link_outage` at its default, LINK_OUTAGE_S)."""
TAKEOFF_RESEND_S = 4.0
"""s: a Tello that heard `takeoff` has its motors up and its height above 0 well within this (about 2 s); still
at 0 after it, the datagram was lost and `takeoff` goes again."""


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
    """A subclass of djitellopy's frame reader whose `frame` setter also calls `_on_frame`, and whose decoder
    converts frames to RGB with PyAV's `to_ndarray` (same pixels as djitellopy's PIL round trip, no copies)."""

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

        def update_frame(self):
            """djitellopy 2.5.0's `update_frame`, with `frame.to_ndarray(format="rgb24")` for
            `np.array(frame.to_image())`: PyAV makes both from the same `reformat(format="rgb24")`."""
            import av

            from djitellopy.tello import TelloException

            try:
                for frame in self.container.decode(video=0):
                    rgb = frame.to_ndarray(format="rgb24")
                    if self.with_queue:
                        self.frames.append(rgb)
                    else:
                        self.frame = rgb
                    if self.stopped:
                        self.container.close()
                        break
            except av.error.ExitError:
                raise TelloException("Do not have enough frames for decoding, please try again or increase video "
                                     "fps before get_frame_read()")

    return NotifyingFrameRead


class TelloLink:
    """One Tello, its video, state and commands. Thread-safe where the loop needs it to be."""

    def __init__(self, host: str, port: int, on_frame: Callable[[np.ndarray, float], None],
                 takeoff_timeout: float = 15.0, land_wait: float = 12.0):
        import djitellopy.tello as tello_module
        from djitellopy import Tello

        Tello.LOGGER.setLevel(logging.WARNING)  # it logs every command at INFO
        self._tello_module = tello_module  # its module-wide socket (`client_socket`) and state table (`drones`)
        self._drones = tello_module.drones
        self.host, self.port = host, port
        self.on_frame = on_frame
        self.takeoff_timeout, self.land_wait = takeoff_timeout, land_wait
        self.tello = Tello(host=host, retry_count=1)
        self.tello.address = (host, port)  # djitellopy always addresses port 8889; a mock may listen elsewhere
        self.video_error: str | None = None
        self.takeoff_result: str | None = None
        self.takeoff_sends = 0  # takeoff datagrams sent (more than one: the first was lost)
        self._takeoff_replies_dropped = False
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

        try:  # djitellopy's get_frame_read, with our reader: its decoder thread must run our update_frame
            reader = _notifying(BackgroundFrameRead)(self.tello, self.tello.get_udp_video_address())
            reader._on_frame = self.on_frame
            self.tello.background_frame_read = reader
            reader.start()
            self._reader = reader
        except Exception as e:  # TelloException, av errors
            self.video_error = f"{type(e).__name__}: {e}"
            log.warning("video: %s", self.video_error)

    # -- state ----------------------------------------------------------------------------------------

    def poll_state(self, now: float) -> tuple[dict | None, float | None, bool]:
        """(newest state fields, their age in s, whether they are new since the last poll)."""
        try:  # Tello.get_current_state(), without its wrapper: the module-wide table of the drone's host
            state = self._drones[self.tello.address[0]]["state"]
        except KeyError:  # the module-wide entry is gone (end())
            state = None
        new = bool(state) and state is not self._state_obj
        if new:
            self._state_obj, self._state_time = state, now
        age = None if self._state_time is None else now - self._state_time
        return (self._state_obj or None), age, new

    # -- commands -------------------------------------------------------------------------------------

    def send_rc(self, a: int, b: int, c: int, d: int) -> None:
        """`rc a b c d` on djitellopy's socket to the drone, as `send_command_without_return` sends it."""
        self._tello_module.client_socket.sendto(f"rc {int(a)} {int(b)} {int(c)} {int(d)}".encode(),
                                                self.tello.address)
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

    def _responses(self) -> list:
        """djitellopy's queue of replies from this drone (module-wide, first in first out)."""
        return self._drones[self.tello.address[0]]["responses"]

    def _on_the_ground(self) -> bool:
        """The Tello's own state says height 0: a takeoff it heard would have it climbing by now."""
        state = self._drones.get(self.tello.address[0], {}).get("state") or {}
        try:
            return int(state["h"]) <= 0
        except (KeyError, TypeError, ValueError):  # no state yet, or a field we cannot read: not known
            return False

    def _take_off(self) -> str:
        """`takeoff`, sent again every `TAKEOFF_RESEND_S` while the Tello's state still says it is on the ground
        (the datagram was lost: a lossy Wi-Fi eats about one command in ten); the first reply, or "no reply" after
        `takeoff_timeout`. Never sent again once the drone is off the ground, whatever the reply."""
        responses = self._responses()
        start = time.monotonic()
        sent = None
        while time.monotonic() - start < self.takeoff_timeout:
            if sent is None or (time.monotonic() - sent > TAKEOFF_RESEND_S and self._on_the_ground()):
                self._tello_module.client_socket.sendto(b"takeoff", self.tello.address)
                self.takeoff_sends += 1
                sent = time.monotonic()
            if responses:
                return responses.pop(0).decode("utf-8", "replace").rstrip("\r\n")
            time.sleep(0.05)
        return "no reply"

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            try:
                if job == "takeoff":
                    reply = self._take_off()
                    self.takeoff_result = "ok" if reply.strip().lower() == "ok" else (reply or "no reply")
                    if self.takeoff_result == "ok":
                        self.tello.is_flying = True
                elif job == "land":
                    # A takeoff sent twice may answer twice: the spare reply is not this land's, and djitellopy
                    # would hand it to the land as its own. Drop it once, before the first land; after that every
                    # queued reply answers a land (a retry's), and the first `ok` is the Tello's word.
                    if self.takeoff_sends > 1 and not self._takeoff_replies_dropped:
                        self._responses().clear()
                        self._takeoff_replies_dropped = True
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
