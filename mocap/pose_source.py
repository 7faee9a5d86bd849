"""Flight-side pose source: the newest trusted pose per rigid body, and how old it is.

    source = PoseSource("loopback")            # or a zenoh.Session, or a zenoh.Config
    pose = source.latest("tello1")             # mocap.wire.Pose or None
    age = source.age("tello1")                 # s since it arrived (monotonic), or None
    if source.is_stale("tello1"): ...          # no pose, too old, or not tracked
    for line in source.take_events(): log(line)  # forgeries and rejected samples since the last call

Ages use this host's monotonic clock at receipt, so they need no clock
agreement with the bridge's host. ``capture_age`` also gives the age since
the camera exposure, from the pose's capture time (wall clock; meaningful
across hosts only as far as their clocks agree, e.g. by NTP/PTP).

Every pose is checked before it is used (:mod:`mocap.pose_checks`: values,
frame numbers against the clock, speed, static bodies, one source per body)
and, with the local profile, its signature is checked against the key in the
per-user credentials file (:mod:`mocap.credentials`, :func:`mocap.wire.verify`).
A pose that fails is not used; it is counted (``forgeries``,
``unauthenticated``), described in :meth:`take_events`, and its body counts as
lost (tracking flag clear in what :meth:`latest` returns, so
:meth:`is_stale` is true) for ``limits.lost_hold_s`` after the last one.
"""

from __future__ import annotations

import collections
import threading
import time

from mocap import wire
from mocap.pose_checks import LIMITS, PoseChecker, PoseLimits

EVENT_INTERVAL_S = 1.0      # one event line per body and kind of problem per second; the rest are counted
MAX_EVENTS = 256            # events kept until take_events(); older ones are dropped (and counted)
MAX_BODIES = 256            # bodies given their own state and event lines; refusals for names beyond are pooled


class PoseSource:
    def __init__(self, session_or_config=None, *, stale_after: float = 0.1,
                 listen: list[str] | None = None, connect: list[str] | None = None,
                 credentials="auto", static_bodies=("box",), limits: PoseLimits = LIMITS):
        """``credentials``: whose key poses must be signed with: ``"auto"`` (the per-user file for the
        local profiles ``None``/``"loopback"``; nothing for a session, a zenoh.Config or another
        profile), ``None`` (no signature check), ``True``, a path, or a ``mocap.credentials.Credentials``.
        ``static_bodies``: bodies that must stay where they were first tracked (the goal)."""
        import zenoh

        from mocap.zenoh_config import AUTO, load_config, resolve_credentials

        self.stale_after = stale_after
        if isinstance(session_or_config, (zenoh.Session, zenoh.Config)):
            creds = resolve_credentials(None, credentials) if credentials != AUTO else None
        else:
            creds = resolve_credentials(session_or_config, credentials)
        self.credentials = creds
        self._key = None if creds is None else creds.pose_key
        if isinstance(session_or_config, zenoh.Session):
            self._session = session_or_config
            self._own = False
        else:
            cfg = session_or_config if isinstance(session_or_config, zenoh.Config) else load_config(
                session_or_config, listen=listen, connect=connect, credentials=creds)
            self._session = zenoh.open(cfg)
            self._own = True
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._latest: dict[str, tuple[wire.Pose, int]] = {}
        self.checker = PoseChecker(limits, set(static_bodies or ()))
        self.status: dict | None = None
        self.status_received_ns: int | None = None
        self.rejected = 0                     # payloads that did not decode
        self.unauthenticated = 0              # samples without a valid signature (when one is required)
        self.forgeries = 0                    # poses that failed a check (pose_checks)
        self.received = 0
        self._events: collections.deque = collections.deque()
        self.events_dropped = 0
        self._event_last: dict[tuple, int] = {}
        self._event_suppressed: dict[tuple, int] = {}
        self._suspected: set[str] = set()
        self._subs = [
            self._session.declare_subscriber(wire.ALL_POSES, self._on_pose),
            self._session.declare_subscriber(wire.STATUS_KEY, self._on_status),
        ]

    # -- events --------------------------------------------------------------------------------

    def _event(self, key: tuple, text: str, now_ns: int) -> None:
        """Keep an event line (the lock is held), at most one per ``key`` per EVENT_INTERVAL_S."""
        last = self._event_last.get(key)
        if last is not None and now_ns - last < EVENT_INTERVAL_S * 1e9:
            self._event_suppressed[key] = self._event_suppressed.get(key, 0) + 1
            return
        more = self._event_suppressed.pop(key, 0)
        if more:
            text += f" (and {more} more like it since the last report)"
        self._event_last[key] = now_ns
        if len(self._events) >= MAX_EVENTS:
            self._events.popleft()
            self.events_dropped += 1
        self._events.append(text)

    def take_events(self) -> list[str]:
        """The event lines (forgeries, rejected or unsigned samples, recoveries) since the last call."""
        if not self._events and not self.events_dropped:  # the usual case, without waiting for a callback's lock
            return []
        with self._lock:
            out = list(self._events)
            self._events.clear()
            if self.events_dropped:
                out.insert(0, f"mocap: {self.events_dropped} older pose events were dropped unread")
                self.events_dropped = 0
        return out

    def counters(self) -> dict:
        """What was refused so far: totals, and forgeries per body."""
        with self._lock:
            return {"received": self.received, "rejected": self.rejected,
                    "unauthenticated": self.unauthenticated, "forgeries": self.forgeries,
                    "forgeries_by_body": {n: st.forgeries for n, st in self.checker.bodies.items()
                                          if st.forgeries}}

    def mark_static(self, name: str) -> None:
        """``name`` (e.g. the goal) must stay where it is first tracked."""
        with self._lock:
            self.checker.mark_static(name)

    def suspect(self, name: str) -> bool:
        """Whether ``name`` counts as lost now because of a recent forgery."""
        with self._lock:
            return self.checker.suspect(name, time.monotonic_ns())

    # -- subscriber callbacks (Zenoh's threads) ---------------------------------------------

    def _on_pose(self, sample) -> None:
        now = time.monotonic_ns()
        key = str(sample.key_expr)
        try:
            name = wire.name_from_key(key)
        except wire.WireError as exc:
            with self._lock:
                self.rejected += 1
                self._event(("?", "decode"), f"mocap: rejected a sample on {key!r}: {exc}", now)
            return
        payload = sample.payload.to_bytes()
        att = sample.attachment
        att = None if att is None else att.to_bytes()
        # The signature (once per message) and the payload are checked before taking the lock: they are pure
        # functions of the sample and of a key fixed at start, and the flight loop takes this lock at every tick
        # (latest_with_age), so it waits only for the per-body checks below. What a failure does is unchanged
        # and still decided under the lock, in the same order (too many names, signature, payload).
        source, unsigned, pose, undecodable = wire.stream_id(att), None, None, None
        if self._key is not None:
            try:
                source = wire.verify(self._key, key, payload, att)
            except wire.WireError as exc:
                unsigned = exc
        if unsigned is None:
            try:
                pose = wire.decode_pose(payload, name)
            except wire.WireError as exc:
                undecodable = exc
        with self._cond:
            if name not in self.checker.bodies and len(self.checker.bodies) >= MAX_BODIES:
                # no state for ever more names (a forger could invent them): take no new body
                self.forgeries += 1
                self._event(("*", "names"), f"mocap: refused a pose of {name!r}: more than {MAX_BODIES} "
                            "body names seen", now)
                return
            if unsigned is not None:
                exc = unsigned
                self.unauthenticated += 1
                self.forgeries += 1
                self.checker.forged(name, now, f"not signed by the bridge ({exc})")
                self._suspected.add(name)
                self._event((name, "signature"), f"mocap: {name}: refused a pose not signed with this "
                            f"user's key ({exc}); tracking of {name} treated as lost", now)
                return
            if undecodable is not None:
                self.rejected += 1
                self._event(("*", "decode"), f"mocap: {name}: rejected a pose payload: {undecodable}", now)
                return
            verdict = self.checker.check(name, pose, now, source)
            if verdict.problem is not None:
                self.forgeries += 1
                self._suspected.add(name)
                self._event((name, verdict.kind), f"mocap: {name}: forged or inconsistent pose, frame "
                            f"{pose.frame_number}: {verdict.problem}; tracking of {name} treated as lost for "
                            f"{self.checker.limits.lost_hold_s:g} s", now)
                return
            if not verdict.accept:
                return                          # a duplicate of the pose already held
            if verdict.note:
                self._event((name, "note"), f"mocap: {name}: {verdict.note}", now)
            if name in self._suspected and not self.checker.suspect(name, now):
                self._suspected.discard(name)
                self._event((name, "recovered"), f"mocap: {name}: poses consistent again after "
                            f"{self.checker.bodies[name].forgeries} refused so far", now)
            self._latest[name] = (pose, now)
            self.received += 1
            self._cond.notify_all()

    def _on_status(self, sample) -> None:
        now = time.monotonic_ns()
        payload = sample.payload.to_bytes()
        try:
            if self._key is not None:
                att = sample.attachment
                wire.verify(self._key, str(sample.key_expr), payload, None if att is None else att.to_bytes())
            status = wire.decode_status(payload)
        except wire.WireError as exc:
            with self._lock:
                self.rejected += 1
                self._event(("status", "decode"), f"mocap: rejected a bridge status: {exc}", now)
            return
        self.status = status
        self.status_received_ns = now

    # -- queries ------------------------------------------------------------------------------

    def names(self) -> list[str]:
        with self._lock:
            return sorted(self._latest)

    def _entry(self, name: str):
        """(pose, received ns) with the tracking flag cleared while the body is suspect (lock not held).

        Read without the lock: the flight loop calls this at every tick, and a subscriber callback holds the lock
        for all of a pose's checks (and keeps it while the OS runs something else). Both reads are single
        operations the interpreter does atomically: the newest accepted entry (replaced whole, never changed in
        place) and the body's `lost_until_ns` (set before a refused pose's callback returns). Each answer is
        the one the lock would give at a moment between the two reads: a forgery refused in between is seen
        at the next call, as a pose arriving just after this one would be."""
        entry = self._latest.get(name)
        if entry is not None and self.checker.suspect(name, time.monotonic_ns()):
            pose, t = entry
            entry = (pose._replace(flags=pose.flags & ~wire.FLAG_TRACKING_VALID), t)
        return entry

    def latest(self, name: str) -> wire.Pose | None:
        entry = self._entry(name)
        return None if entry is None else entry[0]

    def latest_with_age(self, name: str) -> tuple[wire.Pose | None, float | None]:
        entry = self._entry(name)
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
        ``stale_after``), Motive has lost tracking of the body, or a recent forgery
        makes it count as lost."""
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
                    break
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)
        return self.latest(name)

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
