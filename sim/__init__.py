"""The stand-in for hardware: the PyBullet twin of an arena, Gymnasium
environments, the mock Tello, the simulated Motive, fault injection and the
launcher that starts them together. Never imported by flight code except
lazily for `fly --sim`."""
