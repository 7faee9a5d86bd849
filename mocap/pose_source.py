"""Flight-side pose source: the newest pose per rigid body, and how old it is.

    source = PoseSource("loopback")            # or a zenoh.Session, or a zenoh.Config
    pose = source.latest("tello1")             # mocap.wire.Pose or None
    age = source.age("tello1")                 # s since it arrived (monotonic), or None
    if source.is_stale("tello1"): ...          # no pose, too old, or not tracked

Ages use this host's monotonic clock at receipt, so they need no clock
agreement with the bridge's host. ``capture_age`` also gives the age since
the camera exposure, from the pose's capture time (wall clock; meaningful
across hosts only as far as their clocks agree, e.g. by NTP/PTP).
"""

from __future__ import annotations

import threading
import time

from mocap import wire


class PoseSource:
    def __init__(self, session_or_config=None, *, stale_after: float = 0.1,
                 listen: list[str] | None = None, connect: list[str] | None = None):
        import zenoh

        self.stale_after = stale_after
        if isinstance(session_or_config, zenoh.Session):
            self._session = session_or_config
            self._own = False
        else:
            from mocap.zenoh_config import load_config

            cfg = session_or_config if isinstance(session_or_config, zenoh.Config) else load_config(
                session_or_config, listen=listen, connect=connect)
            self._session = zenoh.open(cfg)
            self._own = True
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._latest: dict[str, tuple[wire.Pose, int]] = {}
        self.status: dict | None = None
        self.status_received_ns: int | None = None
        self.rejected = 0                     # payloads that did not decode
        self.received = 0
        self._subs = [
            self._session.declare_subscriber(wire.ALL_POSES, self._on_pose),
            self._session.declare_subscriber(wire.STATUS_KEY, self._on_status),
        ]

    # -- subscriber callbacks (Zenoh's threads) ---------------------------------------------

    def _on_pose(self, sample) -> None:
        now = time.monotonic_ns()
        try:
            name = wire.name_from_key(sample.key_expr)
            pose = wire.decode_pose(sample.payload.to_bytes(), name)
        except wire.WireError:
            self.rejected += 1
            return
        with self._cond:
            prev = self._latest.get(name)
            # keep the newest frame: an older frame arriving late does not replace
            # it (unless what we hold is over 0.5 s old: Motive restarted its count)
            if prev is not None and 0 < prev[0].frame_number - pose.frame_number < 1 << 31 \
                    and now - prev[1] < 500_000_000:
                return
            self._latest[name] = (pose, now)
            self.received += 1
            self._cond.notify_all()

    def _on_status(self, sample) -> None:
        try:
            status = wire.decode_status(sample.payload.to_bytes())
        except wire.WireError:
            self.rejected += 1
            return
        self.status = status
        self.status_received_ns = time.monotonic_ns()

    # -- queries ------------------------------------------------------------------------------

    def names(self) -> list[str]:
        with self._lock:
            return sorted(self._latest)

    def latest(self, name: str) -> wire.Pose | None:
        with self._lock:
            entry = self._latest.get(name)
        return None if entry is None else entry[0]

    def latest_with_age(self, name: str) -> tuple[wire.Pose | None, float | None]:
        with self._lock:
            entry = self._latest.get(name)
        if entry is None:
            return None, None
        return entry[0], (time.monotonic_ns() - entry[1]) / 1e9

    def age(self, name: str) -> float | None:
        """Seconds since the newest pose of ``name`` arrived, or None if none has."""
        return self.latest_with_age(name)[1]

    def capture_age(self, name: str) -> float | None:
        """Seconds since the camera exposure of the newest pose (wall clocks)."""
        pose = self.latest(name)
        return None if pose is None else (time.time_ns() - pose.capture_time_ns) / 1e9

    def is_stale(self, name: str, max_age: float | None = None) -> bool:
        """True if there is no pose, it is older than ``max_age`` (default
        ``stale_after``) or Motive has lost tracking of the body."""
        pose, age = self.latest_with_age(name)
        limit = self.stale_after if max_age is None else max_age
        return pose is None or age > limit or not pose.tracking_valid

    def staleness(self, names=None, max_age: float | None = None) -> dict[str, dict]:
        """Per body: age (s or None), tracking flag and whether it is stale."""
        out = {}
        for name in (names if names is not None else self.names()):
            pose, age = self.latest_with_age(name)
            out[name] = {"age": age, "tracking_valid": bool(pose and pose.tracking_valid),
                         "stale": self.is_stale(name, max_age)}
        return out

    def wait_for(self, name: str, timeout: float, newer_than: int | None = None) -> wire.Pose | None:
        """Block until a pose of ``name`` (with a frame number above ``newer_than``) arrives."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                entry = self._latest.get(name)
                if entry is not None and (newer_than is None or entry[0].frame_number > newer_than):
                    return entry[0]
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def close(self) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:
                pass
        self._subs = []
        if self._own:
            self._session.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
