"""Fault profiles for the mock Tello, the simulated Motive, and the twin's drone.

A profile is a named built-in or a TOML/JSON file with one section per
simulated device, so that each device reads only its own section:

```toml
seed = 7                     # optional; the default seed for every section
description = "lossy wifi"   # optional

[tello]
drop_commands = 0.2          # fraction of received commands silently lost (no action, no reply)
lose_first = ["takeoff"]     # these commands (first word) are lost the first time they arrive
reply_delay_s = 0.3          # every reply sent this late (the command acts at once)
reply_jitter_s = 0.1         # plus a uniform 0..jitter extra delay
error_commands = ["takeoff"] # these commands (first word) answer `error_reply` and do nothing
error_rate = 1.0             # ...with this probability
error_reply = "error"
drop_state = 0.5             # fraction of state packets not sent
drop_video = 0.05            # fraction of video datagrams not sent
video_freeze = { after_s = 2.0, duration_s = 3.0, mode = "stall" }  # after streamon; "stall" | "repeat"
battery_sag = { after_s = 0.0, percent = 60.0, per_minute = 0.0 }   # after `command`
link_loss = { after_s = 5.0, duration_s = 4.0 }                     # after `command`; duration 0 = forever

[motive]                     # read by sim/motive.py; this module keeps it as a plain dict

[drone]                      # the twin's drone unlike the default one (sim/twin.py MotionParams)
speed_per_unit = 0.03        # m/s per horizontal rc unit (default 0.04): what `tello-npe calibrate` measures
vertical_per_unit = 0.01     # m/s per rc unit, climb
yaw_rate_per_unit_deg = 1.0  # deg/s per rc unit
tau_horizontal = 0.25        # s, how fast it reaches a commanded velocity
```

Every random draw comes from a per-kind generator seeded from (seed, kind),
so one fault's draws never shift another's: a seed and a profile reproduce a
run. Times are relative to the event named (`command` or `streamon`) on the
mock's monotonic clock; the ``TelloFaultInjector`` methods take that elapsed
time as an argument, so this module has no clock and no I/O.
"""

from __future__ import annotations

import json
import random
import zlib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from tello_npe.tomlfile import dataclass_from_table, read_toml, within


class FaultProfileError(ValueError):
    """A fault profile that cannot be used; the message names the source and key."""


_PROBABILITY = within(0, 1)  # a fraction of events, or the chance of one
_AFTER = within(0, 3600, "s")  # a time after an event, or a duration: within an hour-long test
_SEED = within(0, None)


@dataclass(frozen=True)
class Window:
    """A time window: starts ``after_s`` after its event, lasts ``duration_s`` (0 = forever)."""

    after_s: float = field(default=0.0, metadata=_AFTER)
    duration_s: float = field(default=0.0, metadata=_AFTER)

    def active(self, elapsed: float | None) -> bool:
        if elapsed is None or elapsed < self.after_s:
            return False
        return self.duration_s <= 0 or elapsed < self.after_s + self.duration_s


@dataclass(frozen=True)
class VideoFreeze(Window):
    # "stall": no datagrams at all; "repeat": the same picture keeps coming
    mode: str = field(default="stall", metadata={"choices": ("stall", "repeat")})


@dataclass(frozen=True)
class BatterySag:
    after_s: float = field(default=0.0, metadata=_AFTER)  # after `command`
    percent: float = field(default=0.0, metadata=within(0, 100, "%"))  # sudden drop of this many percent at after_s
    per_minute: float = field(default=0.0, metadata=within(0, 100, "%/min"))  # plus this many percent a minute

    def offset(self, elapsed: float | None) -> float:
        if elapsed is None or elapsed < self.after_s or (self.percent <= 0 and self.per_minute <= 0):
            return 0.0
        return self.percent + self.per_minute * (elapsed - self.after_s) / 60.0


@dataclass(frozen=True)
class TelloFaults:
    """What goes wrong between the client and the mock Tello (the `[tello]` table). All off by default."""

    seed: int = field(default=0, metadata=_SEED)
    drop_commands: float = field(default=0.0, metadata=_PROBABILITY)
    lose_first: tuple[str, ...] = ()  # these commands (first word) are lost, unanswered, the first time they arrive
    reply_delay_s: float = field(default=0.0, metadata=within(0, 10, "s"))  # beyond djitellopy's 7 s timeout
    reply_jitter_s: float = field(default=0.0, metadata=within(0, 10, "s"))
    error_commands: tuple[str, ...] = ()
    error_rate: float = field(default=1.0, metadata=_PROBABILITY)
    error_reply: str = "error"
    drop_state: float = field(default=0.0, metadata=_PROBABILITY)
    drop_video: float = field(default=0.0, metadata=_PROBABILITY)
    video_freeze: VideoFreeze | None = None
    battery_sag: BatterySag | None = None
    link_loss: Window | None = None

    @property
    def any(self) -> bool:
        return self != TelloFaults(seed=self.seed)


@dataclass(frozen=True)
class DroneVariation:
    """How the twin's drone differs from the default motion model (the `[drone]` table); None keeps the default."""

    speed_per_unit: float | None = field(default=None, metadata=within(0.001, 0.2, "m/s"))  # per rc unit (a, b)
    vertical_per_unit: float | None = field(default=None, metadata=within(0.001, 0.1, "m/s"))  # per rc unit (c)
    yaw_rate_per_unit_deg: float | None = field(default=None, metadata=within(0.05, 10, "deg/s"))  # per rc unit (d)
    tau_horizontal: float | None = field(default=None, metadata=within(0.01, 5, "s"))

    def overrides(self) -> dict[str, float]:
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}


@dataclass(frozen=True)
class FaultProfile:
    name: str
    description: str = ""
    seed: int = 0
    tello: TelloFaults = field(default_factory=TelloFaults)
    drone: DroneVariation = field(default_factory=DroneVariation)
    #: raw sections for other devices (``motive``, ...), validated by their owners
    sections: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def motive(self) -> dict[str, Any]:
        return self.sections.get("motive", {})


# --- built-in profiles ----------------------------------------------------------

BUILTIN: dict[str, dict[str, Any]] = {
    "none": {"description": "no faults"},
    "lossy": {
        "description": "a poor Wi-Fi link: some commands, state packets and video datagrams lost",
        "tello": {"drop_commands": 0.1, "drop_state": 0.2, "drop_video": 0.02},
    },
    "laggy": {
        "description": "slow replies (300-400 ms)",
        "tello": {"reply_delay_s": 0.3, "reply_jitter_s": 0.1},
    },
    "video-freeze": {
        "description": "the picture stalls for 3 s, 2 s after streamon",
        "tello": {"video_freeze": {"after_s": 2.0, "duration_s": 3.0}},
    },
    "low-battery": {
        "description": "the battery reads 60 % lower than the twin's (takeoff refused when nearly empty)",
        "tello": {"battery_sag": {"percent": 60.0, "per_minute": 20.0}},
    },
    "link-loss": {
        "description": "everything stops 10 s after `command`, for 5 s",
        "tello": {"link_loss": {"after_s": 10.0, "duration_s": 5.0}},
    },
    "refuse-takeoff": {
        "description": "takeoff answers error",
        "tello": {"error_commands": ["takeoff"]},
    },
    "slow-drone": {
        "description": "the drone flies 25 % slower per rc unit than the default rc scale says (0.03 m/s)",
        "drone": {"speed_per_unit": 0.03},
    },
}


@dataclass(frozen=True)
class _ProfileFile:
    """A profile's top level: its keys and sections."""

    seed: int = field(default=0, metadata=_SEED)  # the default seed for every section
    description: str = ""
    name: str | None = None
    tello: dict = field(default_factory=dict)  # read with the profile's seed, by parse_tello
    drone: DroneVariation = field(default_factory=DroneVariation)
    motive: dict | None = None  # read by sim/motive.py (MotiveFaults.from_dict)


def parse_tello(section: dict[str, Any], src: str, seed: int) -> TelloFaults:
    """Validate a [tello] table into ``TelloFaults``; its seed is the profile's unless it sets its own."""
    faults = dataclass_from_table(TelloFaults, section, src, "[tello] ", FaultProfileError,
                                  base=TelloFaults(seed=seed))
    for key in ("error_commands", "lose_first"):
        if not all(isinstance(c, str) and c.strip() for c in getattr(faults, key)):
            raise FaultProfileError(f"{src}: [tello] key '{key}' must be a list of command names, got "
                                    f"{section[key]!r}")
    if not faults.error_reply:
        raise FaultProfileError(f"{src}: [tello] key 'error_reply' must be a non-empty string, got ''")
    return replace(faults, error_commands=tuple(c.strip() for c in faults.error_commands),
                   lose_first=tuple(c.strip() for c in faults.lose_first))


def parse_profile(data: dict[str, Any], src: str, name: str | None = None) -> FaultProfile:
    """Validate a profile given as a dict (as loaded from TOML/JSON)."""
    if not isinstance(data, dict):
        raise FaultProfileError(f"{src}: a fault profile must be a table/object, got {data!r}")
    f = dataclass_from_table(_ProfileFile, data, src, "", FaultProfileError)
    sections = {"motive": dict(f.motive)} if f.motive is not None else {}
    return FaultProfile(name=name or f.name or src, description=f.description, seed=f.seed,
                        tello=parse_tello(f.tello, src, f.seed), drone=f.drone, sections=sections)


def load_profile(name_or_path: str | Path | None, seed: int | None = None) -> FaultProfile:
    """A built-in profile by name, or a ``.toml`` / ``.json`` file; ``seed`` overrides the file's."""
    if name_or_path is None or name_or_path == "":
        name_or_path = "none"
    key = str(name_or_path)
    if key in BUILTIN:
        data = dict(BUILTIN[key])
        src = f"built-in fault profile {key!r}"
    else:
        path = Path(key)
        if not path.exists():
            raise FaultProfileError(
                f"fault profile {key!r}: no such file and not a built-in (built-ins: {', '.join(BUILTIN)})")
        src = str(path)
        if path.suffix.lower() == ".json":
            try:
                data = json.loads(path.read_text(encoding="utf-8"))
            except json.JSONDecodeError as e:
                raise FaultProfileError(f"{src}: invalid JSON at line {e.lineno} column {e.colno}: {e.msg}") from None
            except (OSError, UnicodeDecodeError, RecursionError) as e:
                raise FaultProfileError(f"{src}: cannot be read as JSON: {e}") from None
        else:
            data = read_toml(path, FaultProfileError)
    if seed is not None:
        data = dict(data, seed=int(seed))
        if isinstance(data.get("tello"), dict) and "seed" in data["tello"]:
            data["tello"] = dict(data["tello"], seed=int(seed))
    return parse_profile(data, src, name=key)


# --- the runtime side -----------------------------------------------------------


class TelloFaultInjector:
    """Decides, draw by draw, what the mock Tello's faults do. No clock, no I/O.

    Times passed in are seconds since the named event (``since_command``,
    ``since_streamon``), or None when that event has not happened.
    """

    def __init__(self, faults: TelloFaults | None = None):
        self.faults = faults or TelloFaults()
        f = self.faults

        def rng(kind: str) -> random.Random:
            return random.Random(zlib.crc32(f"{f.seed}:{kind}".encode()))

        self._cmd = rng("drop_commands")
        self._delay = rng("reply_delay")
        self._err = rng("error_commands")
        self._state = rng("drop_state")
        self._video = rng("drop_video")
        self._lost_once: set[str] = set()

    def drop_command(self, command: str) -> bool:
        word = command.strip().split(" ", 1)[0] if command.strip() else ""
        if word in self.faults.lose_first and word not in self._lost_once:
            self._lost_once.add(word)  # a datagram the Wi-Fi ate: the drone never heard it
            return True
        p = self.faults.drop_commands
        return p > 0 and self._cmd.random() < p

    def reply_delay(self) -> float:
        f = self.faults
        d = f.reply_delay_s
        if f.reply_jitter_s > 0:
            d += self._delay.uniform(0.0, f.reply_jitter_s)
        return d

    def error_reply(self, command: str) -> str | None:
        """The error text to answer instead of executing ``command``, or None."""
        f = self.faults
        word = command.strip().split(" ", 1)[0] if command.strip() else ""
        if word in f.error_commands and (f.error_rate >= 1.0 or self._err.random() < f.error_rate):
            return f.error_reply
        return None

    def drop_state(self) -> bool:
        p = self.faults.drop_state
        return p > 0 and self._state.random() < p

    def drop_video_datagram(self) -> bool:
        p = self.faults.drop_video
        return p > 0 and self._video.random() < p

    def video_freeze(self, since_streamon: float | None) -> str | None:
        """'stall' or 'repeat' while the video is frozen, else None."""
        vf = self.faults.video_freeze
        if vf is not None and vf.duration_s > 0 and vf.active(since_streamon):
            return vf.mode
        return None

    def battery_offset(self, since_command: float | None) -> float:
        bs = self.faults.battery_sag
        return bs.offset(since_command) if bs is not None else 0.0

    def link_down(self, since_command: float | None) -> bool:
        ll = self.faults.link_loss
        return ll is not None and ll.active(since_command)
