"""Meshcat views of the teleop loop (first version: the room and the robot body)."""

from pydrake.geometry import MeshcatVisualizer, MeshcatVisualizerParams, Role


def add_meshcat_views(builder, meshcat, systems):
    """Adds the room/robot view to `builder`; returns the MeshcatVisualizer."""
    params = MeshcatVisualizerParams()
    params.role = Role.kIllustration
    return MeshcatVisualizer.AddToBuilder(builder, systems.scene_graph, meshcat, params)
