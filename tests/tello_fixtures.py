"""Pytest fixtures: a twin with a mock Tello, flown by a connected, unmodified djitellopy `Tello`.

Use in tests marked ``@pytest.mark.tello`` (djitellopy binds UDP 8889, 8890
and 11111 on all interfaces once per process, so these tests run serially in
their own pytest process):

    @pytest.mark.tello
    def test_battery(tello):                # a connected djitellopy Tello
        assert 0 <= tello.query_battery() <= 100

    @pytest.mark.tello
    def test_more(tello_rig):               # .tello, .mock, .twin, .state(), .wait_until()
        ...

    @pytest.mark.tello
    @pytest.mark.parametrize("tello_rig", [{"faults": TelloFaults(drop_state=0.5)}], indirect=True)
    def test_faulty(tello_rig): ...

    def test_two(tello_rigs):               # a factory: tello_rigs(host="127.0.0.3", ...)

Teardown copes with djitellopy's quirks (REFERENCE.md §3): a frame reader
whose stream has stopped blocks forever holding its port, so teardown sends
it a few key frames until it sees its stop flag; ``end()`` would land
(seconds) and ``Tello.__del__`` calls ``end()`` again later and deletes the
module-wide entry of whatever newer Tello uses the same host, so ended
objects are kept referenced for the rest of the process.
"""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable

import numpy as np
import pytest

MOCK_HOST = "127.0.0.2"  # the fixture's default; 127.0.0.2-127.0.0.9 are the mocks' addresses
MOCK_PORT = 9889

_ended: list[Any] = []  # ended djitellopy objects, kept alive (see module docstring)
_ports_checked = False


def _wait_for_djitellopy_ports(timeout: float = 30.0) -> None:
    """djitellopy's ports are host-wide: wait (a while) for another process to release them."""
    global _ports_checked
    import djitellopy.tello as dt

    if _ports_checked or dt.threads_initialized:
        _ports_checked = True
        return
    from sim.ports import wait_for_djitellopy_ports

    busy = wait_for_djitellopy_ports(timeout)
    if busy:
        pytest.fail(f"UDP port(s) {busy} are held by another process; djitellopy needs them "
                    "(one djitellopy user per host at a time)")
    _ports_checked = True


@dataclass
class TelloRig:
    twin: Any
    mock: Any
    tello: Any
    extra_tellos: list[Any] = field(default_factory=list)

    def state(self):
        with self.mock.lock:
            return self.twin.state

    def wait_until(self, predicate: Callable[[], bool], timeout: float, interval: float = 0.02) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(interval)
        return bool(predicate())


def start_rig(host: str = MOCK_HOST, port: int = MOCK_PORT, arena: str = "lab", seed: int = 0,
              faults: Any = None, layout: Any = None, connect: bool = True, **config: Any) -> TelloRig:
    """A twin, a mock Tello on host:port flying it, and a djitellopy Tello pointed at it."""
    from djitellopy import Tello

    from sim.mock_tello import MockConfig, MockTello
    from sim.twin import Twin
    from tello_npe.arena import load_arena

    _wait_for_djitellopy_ports()
    release_frame_readers(only_stopped=True)  # left blocked by an earlier test, they would hold 11111
    twin = Twin(load_arena(arena), seed=seed)
    if layout is not None:
        twin.reset(layout=layout)
    mock = MockTello(twin, replace(MockConfig(host=host, port=port), **config), faults=faults).start()
    try:
        tello = Tello(host=host, retry_count=1)
        tello.address = (host, port)  # djitellopy always addresses port 8889; the mock listens elsewhere
        if connect:
            tello.connect()
    except BaseException:
        mock.close()
        twin.close()
        raise
    return TelloRig(twin=twin, mock=mock, tello=tello)


def _reader_threads() -> list[tuple[threading.Thread, Any]]:
    from djitellopy.tello import BackgroundFrameRead

    out = []
    for t in threading.enumerate():
        target = getattr(t, "_target", None)
        owner = getattr(target, "__self__", None)
        if isinstance(owner, BackgroundFrameRead) and t.is_alive():
            out.append((t, owner))
    return out


def release_frame_readers(timeout: float = 4.0, client_ip: str = "127.0.0.1", only_stopped: bool = False) -> None:
    """Stop every live djitellopy frame reader in this process, feeding it key frames until it notices
    (``only_stopped``: only those already told to stop, e.g. by ``streamoff()``, and stuck since).

    djitellopy's reader checks its stop flag only after it decodes a frame,
    so a reader whose stream has stopped would block forever holding its
    port (11111). Whatever sent the stream, a few small IDR frames sent here
    to the reader's port let it close.
    """
    from sim.video import H264Encoder, packetise

    readers = [(t, r) for t, r in _reader_threads() if r.stopped or not only_stopped]
    if not readers:
        return
    ports = set()
    for _, reader in readers:
        reader.stopped = True
        ports.add(int(str(reader.address).rsplit(":", 1)[-1]))
    enc = H264Encoder(160, 120, fps=30, gop=1)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    frame = np.zeros((120, 160, 3), np.uint8)
    deadline = time.monotonic() + timeout
    try:
        while any(t.is_alive() for t, _ in readers) and time.monotonic() < deadline:
            au = enc.encode(frame)
            for port in ports:
                for d in packetise(au):
                    try:
                        sock.sendto(d, (client_ip, port))
                    except OSError:
                        pass
            time.sleep(0.03)
    finally:
        sock.close()
        enc.close()
    stuck = [t.name for t, _ in readers if t.is_alive()]
    if stuck:
        raise RuntimeError(f"djitellopy frame reader(s) did not stop: {stuck}")


def stop_rig(rig: TelloRig) -> None:
    """End the djitellopy objects, then the mock and the twin; no thread or socket left behind."""
    errors: list[BaseException] = []
    try:
        release_frame_readers()
    except BaseException as e:  # keep tearing down
        errors.append(e)
    for tello in [rig.tello, *rig.extra_tellos]:
        if tello is None:
            continue
        tello.is_flying = False  # the twin is thrown away: no need to wait for a landing
        tello.stream_on = False
        try:
            tello.end()
        except BaseException as e:
            errors.append(e)
        _ended.append(tello)
    try:
        rig.mock.close()
    finally:
        rig.twin.close()
    if errors:
        raise errors[0]


@pytest.fixture
def tello_rig(request):
    """A connected rig on 127.0.0.2:9889 (``indirect`` parameters: start_rig's keyword arguments)."""
    kwargs = dict(getattr(request, "param", None) or {})
    rig = start_rig(**kwargs)
    try:
        yield rig
    finally:
        stop_rig(rig)


@pytest.fixture
def tello(tello_rig):
    """A djitellopy ``Tello`` connected to a mock flying a fresh twin of the lab."""
    return tello_rig.tello


@pytest.fixture
def tello_rigs():
    """A factory for several rigs at once (different hosts); all stopped at the end."""
    rigs: list[TelloRig] = []

    def make(**kwargs: Any) -> TelloRig:
        rig = start_rig(**kwargs)
        rigs.append(rig)
        return rig

    try:
        yield make
    finally:
        errors = []
        for rig in reversed(rigs):
            try:
                stop_rig(rig)
            except BaseException as e:
                errors.append(e)
        if errors:
            raise errors[0]
