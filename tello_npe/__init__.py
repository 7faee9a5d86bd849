"""tello-npe: NPE-DRL navigation for the DJI Tello EDU, with a hardware-free twin.

Package map (see docs/ARCHITECTURE.md):
  arena, geometry, actions, fuzzy, apf, observation  -- pure core shared by training and flight
  policy/   -- the ONNX runtime the flight uses (no torch)
  learn/    -- D3QN / NPE-DRL training, evaluation, export (torch; never imported by flight)
  flight/   -- the flight loop, the safety supervisor, flight logs and replay
  cli       -- the `tello-npe` command
"""

__version__ = "0.1.0"
