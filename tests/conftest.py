"""Shared pytest configuration."""

# The mock Tello fixtures (tello, tello_rig, tello_rigs): see tests/tello_fixtures.py.
pytest_plugins = ["tello_fixtures"]
