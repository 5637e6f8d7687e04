"""Offscreen rendering of a scene from arbitrary camera poses, outside any simulation.

`SceneRenderer` owns a private SceneGraph holding only the room, so ground-truth foresight,
exploration scans and evaluation can render without touching the running diagram.
"""

import numpy as np
from pydrake.geometry import MakeRenderEngineVtk, SceneGraph
from pydrake.math import RigidTransform
from pydrake.systems.framework import DiagramBuilder

from nerfcbf_drake.camera import RENDERER_NAME
from nerfcbf_drake.scene import add_scene_geometry, scene_render_engine_params


def add_renderer(scene_graph):
    """Adds the VTK renderer every camera of the project uses (with the room's lights)."""
    scene_graph.AddRenderer(RENDERER_NAME, MakeRenderEngineVtk(scene_render_engine_params()))


class SceneRenderer:
    """Renders depth (and colour) images of a static scene at given camera poses X_WC."""

    def __init__(self, scene, camera_config):
        self.scene = scene
        self.camera_config = camera_config.validate()
        builder = DiagramBuilder()
        scene_graph = builder.AddSystem(SceneGraph())
        add_renderer(scene_graph)
        add_scene_geometry(scene_graph, scene, builder=builder, roles=("perception",))
        self._diagram = builder.Build()
        self._context = self._diagram.CreateDefaultContext()
        self._scene_graph = scene_graph
        sg_context = scene_graph.GetMyContextFromRoot(self._context)
        self._query = scene_graph.get_query_output_port().Eval(sg_context)
        self._world = scene_graph.world_frame_id()
        self._depth_camera = camera_config.depth_camera()
        self._color_camera = camera_config.color_camera()

    @staticmethod
    def _as_transforms(X_WC):
        X_WC = np.asarray(X_WC, dtype=np.float64)
        if X_WC.shape == (4, 4):
            X_WC = X_WC[None]
        if X_WC.ndim != 3 or X_WC.shape[1:] != (4, 4):
            raise ValueError(f"camera poses must have shape (N, 4, 4), got {X_WC.shape}")
        if not np.all(np.isfinite(X_WC)):
            raise ValueError("camera poses contain NaN or inf")
        return [RigidTransform(X) for X in X_WC]

    def render_depth(self, X_WC):
        """(N, 4, 4) poses -> (N, h, w) float32 z-depth images (inf: beyond range, 0: too near)."""
        transforms = self._as_transforms(X_WC)
        out = np.empty((len(transforms),) + self.camera_config.shape, np.float32)
        for i, X in enumerate(transforms):
            image = self._query.RenderDepthImage(self._depth_camera, self._world, X)
            out[i] = np.asarray(image.data)[:, :, 0]
        return out

    def render_color(self, X_WC):
        """(N, 4, 4) poses -> (N, h, w, 3) uint8 RGB images."""
        transforms = self._as_transforms(X_WC)
        out = np.empty((len(transforms),) + self.camera_config.shape + (3,), np.uint8)
        for i, X in enumerate(transforms):
            image = self._query.RenderColorImage(self._color_camera, self._world, X)
            out[i] = np.asarray(image.data)[:, :, :3]
        return out
