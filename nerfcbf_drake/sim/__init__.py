"""Simulation: the room station, the teleop diagram and its builders, policies, one episode,
Meshcat views."""
