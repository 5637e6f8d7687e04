"""Offscreen rendering of a scene from arbitrary camera poses, outside any simulation.

`SceneRenderer` owns a private SceneGraph holding only the room, so ground-truth foresight,
exploration scans and evaluation can render without touching the running diagram.

Loading the room's meshes into VTK is most of what building a SceneGraph costs (about 0.3 s
for Room1, once per SceneGraph). `make_scene_render_engine` does it once: a VTK engine that
already holds the room, which `add_renderer` hands to any number of SceneGraphs (each gets its
own clone, sharing the loaded meshes, as Drake's contexts already do). A SceneGraph given such
an engine must not register the room with the perception role again (`add_scene_geometry`'s
`roles`): the engine renders it, and the images are the same as a freshly registered room's
(`tests/test_station.py`).
"""

from typing import Optional, cast

import numpy as np
import numpy.typing as npt
from pydrake.geometry import (
    GeometryId,
    MakeRenderEngineVtk,
    PerceptionProperties,
    QueryObject,
    RenderEngine,
    SceneGraph,
)
from pydrake.math import RigidTransform
from pydrake.systems.framework import DiagramBuilder

from nerfcbf_drake.scenes.scene import Scene, add_scene_geometry, scene_render_engine_params
from nerfcbf_drake.sensing.camera import RENDERER_NAME, PinholeCameraConfig
from nerfcbf_drake.thread_budget import configure_rendering


def make_scene_render_engine(scene: Scene) -> RenderEngine:
    """The project's VTK render engine with `scene`'s perception geometry already registered
    (anchored, under ids of its own). Never rendered itself: `add_renderer` clones it into
    each SceneGraph, so it holds no per-episode state and one engine serves every episode of
    a scene."""
    configure_rendering()  # Before the first engine: llvmpipe reads it at its first context.
    engine = MakeRenderEngineVtk(scene_render_engine_params())
    for g in scene.geometries:
        if g.perception is not None:
            engine.RegisterVisual(
                GeometryId.get_new_id(), g.shape, PerceptionProperties(g.perception), g.X_WG, False
            )
    return engine


def add_renderer(scene_graph: SceneGraph, engine: Optional[RenderEngine] = None) -> None:
    """Adds the VTK renderer every camera of the project uses (with the room's lights): a
    clone of `engine` (from `make_scene_render_engine`, the room already in it), or an empty
    one."""
    configure_rendering()
    scene_graph.AddRenderer(
        RENDERER_NAME,
        engine if engine is not None else MakeRenderEngineVtk(scene_render_engine_params()),
    )


class SceneRenderer:
    """Renders depth (and colour) images of a static scene at given camera poses X_WC.

    `render_engine`: `make_scene_render_engine(scene)`, to reuse a scene's loaded meshes
    (same images); None registers the scene here.
    """

    def __init__(
        self,
        scene: Scene,
        camera_config: PinholeCameraConfig,
        render_engine: Optional[RenderEngine] = None,
    ) -> None:
        self.scene = scene
        self.camera_config = camera_config.validate()
        builder = DiagramBuilder()
        scene_graph = SceneGraph()
        builder.AddSystem(scene_graph)
        add_renderer(scene_graph, render_engine)
        if render_engine is None:
            add_scene_geometry(scene_graph, scene, builder=builder, roles=("perception",))
        self._diagram = builder.Build()
        self._context = self._diagram.CreateDefaultContext()
        self._scene_graph = scene_graph
        sg_context = scene_graph.GetMyContextFromRoot(self._context)
        # The port's value is a QueryObject (pydrake's stub says object).
        self._query = cast(QueryObject, scene_graph.get_query_output_port().Eval(sg_context))
        self._world = scene_graph.world_frame_id()
        self._depth_camera = camera_config.depth_camera()
        self._color_camera = camera_config.color_camera()

    @staticmethod
    def _as_transforms(X_WC: npt.ArrayLike) -> list[RigidTransform]:
        X_WC = np.asarray(X_WC, dtype=np.float64)
        if X_WC.shape == (4, 4):
            X_WC = X_WC[None]
        if X_WC.ndim != 3 or X_WC.shape[1:] != (4, 4):
            raise ValueError(f"camera poses must have shape (N, 4, 4), got {X_WC.shape}")
        if not np.all(np.isfinite(X_WC)):
            raise ValueError("camera poses contain NaN or inf")
        return [RigidTransform(X) for X in X_WC]

    def render_depth(self, X_WC: npt.ArrayLike) -> np.ndarray:
        """(N, 4, 4) poses -> (N, h, w) float32 z-depth images (inf: beyond range, 0: too near)."""
        transforms = self._as_transforms(X_WC)
        out = np.empty((len(transforms),) + self.camera_config.shape, np.float32)
        for i, X in enumerate(transforms):
            image = self._query.RenderDepthImage(self._depth_camera, self._world, X)
            out[i] = np.asarray(image.data)[:, :, 0]
        return out

    def render_color(self, X_WC: npt.ArrayLike) -> np.ndarray:
        """(N, 4, 4) poses -> (N, h, w, 3) uint8 RGB images."""
        transforms = self._as_transforms(X_WC)
        out = np.empty((len(transforms),) + self.camera_config.shape + (3,), np.uint8)
        for i, X in enumerate(transforms):
            image = self._query.RenderColorImage(self._color_camera, self._world, X)
            out[i] = np.asarray(image.data)[:, :, :3]
        return out
