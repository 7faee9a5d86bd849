"""djitellopy's host-wide UDP ports, for whoever must wait until another process lets go of them.

djitellopy binds 8889, 8890 and 11111 on all interfaces once per process and
never releases them (REFERENCE §3), so only one process per host can use it
at a time: tests, benchmarks and the fly launcher wait here first.
"""

from __future__ import annotations

import socket
import time

DJITELLOPY_PORTS = (8889, 8890, 11111)


def busy_djitellopy_ports() -> list[int]:
    """The djitellopy ports another process holds right now."""
    busy = []
    for port in DJITELLOPY_PORTS:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("", port))
        except OSError:
            busy.append(port)
        finally:
            s.close()
    return busy


def wait_for_djitellopy_ports(timeout: float, poll: float = 0.5) -> list[int]:
    """Wait up to `timeout` s for the ports to be free; returns those still busy ([] when free)."""
    deadline = time.monotonic() + timeout
    while True:
        busy = busy_djitellopy_ports()
        if not busy or time.monotonic() > deadline:
            return busy
        time.sleep(poll)
