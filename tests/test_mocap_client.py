"""The NatNet client's pure parts: clock sync from echoes, capture-time estimate."""

from __future__ import annotations

from mocap import natnet as nn
from mocap.client import ClockSync, NatNetClient


def test_clock_sync_keeps_the_smallest_round_trip():
    f = 10_000_000                      # 10 MHz server ticks
    true_offset = 5_000_000_000         # local = server + 5 s
    c = ClockSync(window=4)
    assert not c.synced and c.to_local_ns(123, f) is None
    # server reads its clock half-way; a queued reply (long rtt) skews the midpoint
    c.add(100_000_000, 100_400_000, (100_200_000 - true_offset + 50_000) // 100, f)  # rtt 0.4 ms, 50 us skew
    c.add(200_000_000, 200_100_000, (200_050_000 - true_offset) // 100, f)           # rtt 0.1 ms, exact
    c.add(300_000_000, 305_000_000, (300_100_000 - true_offset) // 100, f)           # rtt 5 ms, way off
    assert c.synced and c.rtt_ns == 100_000
    assert c.offset_ns == true_offset
    assert c.to_local_ns((42_000_000_000 - true_offset) // 100, f) == 42_000_000_000
    c.add(1, 0, 0, f)                   # impossible sample ignored
    assert c.rtt_ns == 100_000


def test_capture_time_without_sync_uses_the_server_latency():
    client = NatNetClient("127.0.0.10")
    frame = nn.FrameOfData(frame_number=1, stamp_camera_mid_exposure=1_000, stamp_data_received=1_200,
                           stamp_transmit=1_500)
    # no server info: receipt time
    assert client.capture_time_local_ns(frame, 10_000_000) == (10_000_000, False)
    client.server_info = nn.ServerInfo("Motive", (3, 1, 0, 0), (3, 0, 0, 0), 1_000_000)   # 1 MHz
    # 500 ticks at 1 MHz = 0.5 ms from exposure to transmit
    assert client.capture_time_local_ns(frame, 10_000_000) == (9_500_000, False)
    client.clock.add(0, 2_000, 0, 1_000_000)        # server tick 0 = local 1000 ns
    assert client.capture_time_local_ns(frame, 10_000_000) == (1_000 * 1_000 + 1_000, True)
