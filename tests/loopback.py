"""Test helpers that listen on this machine only."""

from pydrake.geometry import Meshcat, MeshcatParams


def loopback_meshcat() -> Meshcat:
    """A Meshcat server bound to localhost (Drake's default listens on every interface)."""
    params = MeshcatParams()
    params.host = "localhost"
    return Meshcat(params)
