"""The flight: safety supervisor, flight loop, flight logs and replay.

Nothing here imports torch, PyBullet or `sim` at module level.
"""
