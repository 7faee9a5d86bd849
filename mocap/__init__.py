"""Motion capture: OptiTrack NatNet parsing, a NatNet client, the NatNet -> Zenoh
bridge and the flight-side pose source. Stands alone: imports nothing else of
this project (so it can be installed on the Motive PC by itself)."""
