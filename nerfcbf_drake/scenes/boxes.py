"""Boxes put into a scene after it was mapped: the world changed since the map was built.

A `SceneBox` is an upright box (a centre, edge lengths along its own axes, a yaw about z).
`add_boxes(scene, boxes)` returns a new `Scene`: the room plus the boxes, as Drake `Box`
geometries (rendered by every camera, shown in Meshcat) and as triangles of the ground-truth
soup (true clearance, collision scoring, the start-pose check). The new scene keeps the room's
name and file, so its shipped NeRF map is found as before; `nerf.map.scene_info` mixes the
boxes into the scene's content hash, so that map loads as one built for an *earlier version of
the scene* (a warning, `nerf.checkpoint`): it is stale where the boxes are.

The boxes are listed in `TeleopConfig.boxes` (YAML `boxes: [{center: [x, y, z], size: [sx,
sy, sz], yaw: 0.3}]`), so a run or a campaign episode with boxes reruns from its config.
"""

import copy
import dataclasses
import math
from dataclasses import dataclass
from typing import List, Sequence

import numpy as np
import numpy.typing as npt
from pydrake.geometry import Box, IllustrationProperties, PerceptionProperties, Rgba
from pydrake.math import RigidTransform, RollPitchYaw

from nerfcbf_drake.options import check_options, option
from nerfcbf_drake.scenes.scene import Scene, SceneGeometry, shape_triangles

BOX_RGBA = (0.72, 0.55, 0.36, 1.0)  # Cardboard brown.


@dataclass
class SceneBox:
    """An upright box in the world frame."""

    center: List[float] = option(default_factory=list, help="[x, y, z] of its centre, m")
    size: List[float] = option(
        default_factory=list, help="[sx, sy, sz] edge lengths, m", range="(0, 1e4]"
    )
    yaw: float = option(0.0, help="rotation about z, rad", range="[-1e3, 1e3]")

    def validate(self, where: str = "box") -> "SceneBox":
        """Checks the centre, size and yaw; raises ValueError naming `where` and the key."""
        check_options(self, f"{where}.")
        if len(self.center) != 3 or not all(math.isfinite(v) for v in self.center):
            raise ValueError(f"{where}.center must be [x, y, z] (finite), got {self.center}")
        if len(self.size) != 3 or not all(math.isfinite(v) and v > 0 for v in self.size):
            raise ValueError(f"{where}.size must be [sx, sy, sz] (positive), got {self.size}")
        if not math.isfinite(self.yaw):
            raise ValueError(f"{where}.yaw must be finite, got {self.yaw}")
        return self

    def as_dict(self) -> dict:
        """The box as plain YAML/JSON values."""
        return {
            "center": [float(v) for v in self.center],
            "size": [float(v) for v in self.size],
            "yaw": float(self.yaw),
        }

    @property
    def X_WB(self) -> RigidTransform:
        """The box frame in the world (its centre, yawed about z)."""
        p_WB = np.asarray(self.center, float)
        # pydrake's stub reads numpy.ndarray[numpy.float64[3, 1]] as an array of shape float64.
        return RigidTransform(RollPitchYaw(0.0, 0.0, self.yaw), p_WB)  # type: ignore[arg-type]


def box_triangles(box: SceneBox) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (8, 3) in the world frame, triangles (12, 3)) of `box` (outward CCW faces)."""
    vertices, triangles = _box_soup(box)
    X = box.X_WB
    return vertices @ X.rotation().matrix().T + X.translation(), np.asarray(triangles, np.int64)


def _box_soup(box: SceneBox) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, triangles) of `box` in its own frame."""
    soup = shape_triangles(Box(*box.size))
    assert soup is not None  # A Box always has one.
    return soup


def footprint_distance(box: SceneBox, xy: npt.ArrayLike) -> np.ndarray:
    """Planar distance from points `xy` (n, 2) to the box's footprint (0 inside)."""
    xy = np.atleast_2d(np.asarray(xy, dtype=np.float64)) - np.asarray(box.center[:2])
    c, s = math.cos(box.yaw), math.sin(box.yaw)
    local = np.stack([c * xy[:, 0] + s * xy[:, 1], -s * xy[:, 0] + c * xy[:, 1]], axis=1)
    gap = np.maximum(np.abs(local) - 0.5 * np.asarray(box.size[:2]), 0.0)
    return np.hypot(gap[:, 0], gap[:, 1])


def add_boxes(scene: Scene, boxes: Sequence[SceneBox]) -> Scene:
    """A copy of `scene` with `boxes` added (see the module docstring); `scene` is unchanged.

    `scene.extra["boxes"]` lists them (dicts); a cached `MeshDistance` is not carried over (the
    soup changed).
    """
    boxes = [b if isinstance(b, SceneBox) else SceneBox(**b) for b in boxes]
    for i, box in enumerate(boxes):
        box.validate(f"boxes[{i}]")
    if not boxes:
        return scene
    geometries = list(scene.geometries)
    vertices, triangles = [scene.vertices], [scene.triangles]
    count = len(scene.vertices)
    for i, box in enumerate(boxes):
        perception = PerceptionProperties()
        perception.AddProperty("phong", "diffuse", Rgba(*BOX_RGBA))
        illustration = IllustrationProperties()
        illustration.AddProperty("phong", "diffuse", Rgba(*BOX_RGBA))
        local_v, local_t = _box_soup(box)
        geometries.append(
            SceneGeometry(
                f"box_{i}",
                Box(*box.size),
                box.X_WB,
                perception,
                illustration,
                np.asarray(local_v, np.float64),
                np.asarray(local_t, np.int64),
            )
        )
        v, t = box_triangles(box)
        vertices.append(v)
        triangles.append(t + count)
        count += len(v)
    extra = {
        k: copy.copy(v)
        for k, v in scene.extra.items()
        if k not in ("mesh_distance", "boxes", "scene_before_boxes")
    }
    extra["boxes"] = list(scene.extra.get("boxes", [])) + [b.as_dict() for b in boxes]
    extra["scene_before_boxes"] = scene.extra.get("scene_before_boxes", scene)
    if scene.start_pose is None:  # Keep the room's default start (it must not see the boxes).
        from nerfcbf_drake.scenes.scene import default_start_pose

        extra["default_start_pose"] = default_start_pose(scene)
    return dataclasses.replace(
        scene,
        vertices=np.vstack(vertices),
        triangles=np.vstack(triangles),
        extra=extra,
        geometries=geometries,
    )


def scene_with_boxes(scene: Scene, boxes: Sequence[SceneBox]) -> Scene:
    """`scene` with exactly `boxes` added: `scene` itself when it already holds them (a
    campaign passes its cached variant), else `add_boxes` on a scene without boxes.

    Raises:
        ValueError: `scene` already holds other boxes.
    """
    wanted = [(b if isinstance(b, SceneBox) else SceneBox(**b)).as_dict() for b in boxes]
    have = scene.extra.get("boxes", [])
    if have == wanted:
        return scene
    if have:
        raise ValueError(
            f"scene {scene.name} already holds {len(have)} other boxes than the "
            f"{len(wanted)} the config lists"
        )
    return add_boxes(scene, boxes)
