"""`NerfMap`: the field plus what travels with it (scene identity, metadata, fast renderer).

The map is the one object shared between the SLAM core (which trains it and tracks against
it), the predictor (which renders it at candidate poses) and checkpoint I/O. Its renderer keeps
a snapshot of the SDF; writers call `commit()` after changing the field so readers see a
consistent map, never a half-updated one (see docs/nerf_map.md, threading).

The map also carries what makes its predictions trustworthy: what it has observed (unknown
space renders as occupied, `nerf.observed`: a dense field's `observed` grid beside it, a
block field's bits in its blocks) and the calibrated min-depth `margin` (`nerf.calibration`,
kept in the metadata).

The field is a `map_field.MapField` (dense grid or sparse blocks); the map never asks which.
It grows past its build by one call, `cover` (a dense map's window moves, a block map's grid
extends; what it gains is unknown).
"""

import dataclasses
import hashlib
import json
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional, Union, cast

import numpy as np
import numpy.typing as npt
import torch

from nerfcbf_drake.nerf.depth_renderer import FastDepthRenderer, FastRenderConfig
from nerfcbf_drake.nerf.field import FieldConfig, SdfGridField
from nerfcbf_drake.nerf.map_field import Growth, MapField, MapGrowth
from nerfcbf_drake.nerf.observed import observed_from_frames
from nerfcbf_drake.nerf.train import DenseGrid, Frames
from nerfcbf_drake.nerf.window import closed_faces
from nerfcbf_drake.sensing.camera import PinholeCameraConfig

if TYPE_CHECKING:  # Annotations only.
    from nerfcbf_drake.scenes.scene import Scene

# Poses X_WC (N, 4, 4) as numpy (or anything array-like) or a torch tensor.
Poses = Union[npt.ArrayLike, torch.Tensor]

# Metadata key of the min-depth calibration (`nerf.calibration.calibrate_margin`).
CALIBRATION_KEY = "min_depth_calibration"


@dataclasses.dataclass
class GrowthConfig:
    """How online mapping grows the map past its build (`NerfMap.cover`)."""

    grow: bool = True  # False: the map does not grow (`TeleopConfig.map_window = False`).
    # m around the camera the map holds (`NerfSlamCore.cover`); 0: depth_max + truncation.
    reach: float = 0.0


def file_sha256(path: Union[str, Path]) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def scene_info(scene: "Scene") -> dict[str, Any]:
    """What identifies a scene in a checkpoint: name, file name, content hash, bounds.

    Boxes added after the file (`scenes.boxes.add_boxes`, listed in `scene.extra["boxes"]`)
    are part of the content: the hash mixes them in and the file name says how many, so a map
    of the room without them is one of an earlier version of this scene."""
    lo, hi = scene.bounds
    path = Path(scene.path)
    info: dict[str, Any] = {
        "name": scene.name,
        "file": path.name,
        "sha256": file_sha256(path) if path.is_file() else "",
        "bounds_lo": [float(v) for v in lo],
        "bounds_hi": [float(v) for v in hi],
    }
    boxes = scene.extra.get("boxes") if isinstance(getattr(scene, "extra", None), dict) else None
    if boxes:
        h = hashlib.sha256(info["sha256"].encode())
        h.update(json.dumps(boxes, sort_keys=True).encode())
        info["sha256"] = h.hexdigest()
        info["file"] = f"{path.name} + {len(boxes)} box{'es' if len(boxes) > 1 else ''}"
    return info


class NerfMap:
    """A trained (or training) neural implicit map of one scene."""

    def __init__(
        self,
        field: MapField,
        scene: Optional[dict] = None,
        metadata: Optional[dict] = None,
        render_config: Optional[FastRenderConfig] = None,
        observed: Optional[torch.Tensor] = None,
    ):
        """Args:
        field: the `map_field.MapField` (`SdfGridField` or `BlockSdfField`).
        scene: dict from `scene_info` (or None for synthetic fields).
        metadata: free-form dict (training time, held-out accuracy, ...).
        render_config: FastRenderConfig of the accelerated renderer.
        observed: a dense field's (nz, ny, nx) bool tensor of observed SDF vertices
            (`nerf.observed`); None: every vertex counts as observed (maps saved before the
            grid existed), and always for a field on blocks (its bits are in the blocks).
        """
        self.observed = observed
        self.field = field
        self.scene = scene or {}
        self.metadata = dict(metadata or {})
        self.render_config = render_config or FastRenderConfig()
        self.lock = threading.RLock()  # Guards `commit` against concurrent renders.
        self._renderer: Optional[FastDepthRenderer] = None
        self.version = 0  # Increments at every commit, so users can tell maps apart.
        # The margin refreshed online from live frames (`nerf.online_margin`); None: the
        # checkpoint's calibrated margin.
        self.live_margin: Optional[float] = None
        # How the field grows (`MapField.grower`: a dense map's `window.MapWindow`), made at
        # the first `cover`.
        self.grower: Optional[MapGrowth] = None
        self.growths = 0  # Times the map grew past its box (`cover`).
        # Snapshots are frozen copies of the field (`FastDepthRenderer(freeze=True)`), set by
        # the writers of a field whose snapshot would otherwise read it live (a map on blocks
        # once online mapping writes into it); until then such a renderer reads the live
        # field, with one copy of its pool in memory.
        self.frozen_snapshots = False

    @classmethod
    def for_scene(
        cls,
        scene: "Scene",
        field_config: Optional[FieldConfig] = None,
        device: Union[str, torch.device] = "cpu",
        bounds: Optional[tuple[np.ndarray, np.ndarray]] = None,
    ) -> "NerfMap":
        """An empty map sized to a scene's bounds, or to `bounds` (lo, hi) within it (the
        region an exploration scan covers, `nerf.build.explored_bounds`)."""
        lo, hi = scene.bounds if bounds is None else bounds
        return cls(
            SdfGridField(lo, hi, field_config or FieldConfig(), device=device),
            scene=scene_info(scene),
        )

    @property
    def device(self) -> torch.device:
        return self.field.device

    @property
    def has_observed(self) -> bool:
        """Whether the map tells observed from unobserved space (`MapField.has_observed`: a
        dense map's `observed` grid, the observed bits a map on blocks keeps in them)."""
        return self.field.has_observed(self.observed)

    def observed_fraction(self) -> float:
        """Share of the grid's vertices the map has observed."""
        return self.field.observed_fraction(self.observed)

    def cover(self, lo: np.ndarray, hi: np.ndarray) -> Optional[Growth]:
        """Makes the map hold the world box lo .. hi (the space around a camera) as far as
        the scene's bounds reach: a dense map's window moves to hold it where it reaches past
        a closed face (`window.MapWindow`: the grid keeps its size, what leaves it is
        archived), a map on blocks extends its grid by whole blocks (`block_field.BlockGrowth`).
        What the map gains is unknown (solid to renders) until a frame observes it. Returns
        the `map_field.Growth` (the caller carries per-vertex state along it and commits), or
        None: nothing changed (the box was held, or the map has no scene bounds)."""
        if "bounds_lo" not in self.scene:
            return None
        growth = self._grower().cover(lo, hi)
        if growth is not None:
            self.growths += 1
        return growth

    def needs_cover(self, lo: np.ndarray, hi: np.ndarray) -> bool:
        """Whether `cover(lo, hi)` would change the map: cheap, and without the map's lock
        (only the thread that grows the map changes what it reads)."""
        return "bounds_lo" in self.scene and self._grower().needs(lo, hi)

    def _grower(self) -> MapGrowth:
        if self.grower is None:
            self.grower = self.field.grower(self)
        return self.grower

    def covers(self, points: npt.ArrayLike) -> np.ndarray:
        """(P,) bool: which world points (P, 3) lie inside the map's grid. A map built for a
        large scene covers only what its scan explored (`nerf.build.explored_bounds`);
        outside the grid nothing is known."""
        lo, hi = self.field.bounds()
        p = np.atleast_2d(np.asarray(points, np.float64))
        return np.asarray(((p >= lo) & (p <= hi)).all(axis=1))

    @property
    def closed_faces(self) -> Optional[np.ndarray]:
        """(3, 2) bools [axis][low, high]: the grid's faces behind which the scene goes on
        (`nerf.window.closed_faces`; none for a map that spans its scene); None without the
        scene's bounds (synthetic fields). Renders read them as walls: unknown is occupied."""
        if "bounds_lo" not in self.scene:
            return None
        lo, hi = self.field.bounds()
        return closed_faces(lo, hi, self.scene["bounds_lo"], self.scene["bounds_hi"])

    def use_storage(self, storage: str) -> None:
        """Renders from `storage` ("dense" or "blocks", `FastRenderConfig.storage`) from the
        next snapshot on (now, if one is held)."""
        with self.lock:
            if storage != self.render_config.storage:
                self.render_config = dataclasses.replace(self.render_config, storage=storage)
                if self._renderer is not None:
                    self._renderer = FastDepthRenderer(
                        self.field,
                        self.render_config,
                        self.observed,
                        closed_faces=self.closed_faces,
                        freeze=self.frozen_snapshots,
                    )

    @property
    def renderer(self) -> FastDepthRenderer:
        with self.lock:
            if self._renderer is None:
                self._renderer = FastDepthRenderer(
                    self.field,
                    self.render_config,
                    self.observed,
                    closed_faces=self.closed_faces,
                    freeze=self.frozen_snapshots,
                )
            return self._renderer

    def commit(self) -> None:
        """Publishes the field's current state to the renderer (after training steps)."""
        # Built outside the lock, from the last snapshot: the skip grid is updated over what
        # changed since (the same grid as a rebuild, see `depth_renderer.update_skip_grid`).
        renderer = FastDepthRenderer(
            self.field,
            self.render_config,
            self.observed,
            previous=self._renderer,
            closed_faces=self.closed_faces,
            freeze=self.frozen_snapshots,
        )
        with self.lock:
            self._renderer = renderer
            self.version += 1

    def observe(
        self,
        depths: Frames,
        poses: Frames,
        camera_config: PinholeCameraConfig,
        free_depth: float = 0.0,
    ) -> None:
        """Marks the space that depth frames (N, h, w) seen from poses (N, 4, 4) observed in
        a dense map's `observed` grid (visible to renders after the next `commit`). A map
        without an observed grid starts one from these frames: from then on, only what
        frames observed is free. `free_depth` as in `train.fuse_frames` (no-return pixels).
        (A map on blocks marks what it observes as it fuses, `MapField.keyframe_fusion`.)"""
        # Only a dense field keeps an observed grid beside it (a map on blocks marks its
        # bits as it fuses), so the field here is a dense grid: named by its protocol.
        self.observed = observed_from_frames(
            cast(DenseGrid, self.field),
            depths,
            poses,
            camera_config,
            self.observed,
            free_depth=free_depth,
        )

    @property
    def calibrated_margin(self) -> float:
        """Calibrated upper bound (m) on how much farther the map puts the nearest surface of
        a view than it is (`nerf.calibration`); 0.0 for an uncalibrated map."""
        return float(self.metadata.get(CALIBRATION_KEY, {}).get("margin_m", 0.0))

    @property
    def margin(self) -> float:
        """The margin in effect (m): the online one (`live_margin`, set by `NerfSlam` from
        live frames, `nerf.online_margin`) once there is one, else `calibrated_margin`."""
        return self.calibrated_margin if self.live_margin is None else float(self.live_margin)

    @property
    def blocks_inside_unobserved(self) -> bool:
        """Whether a camera inside unobserved space sees an obstacle at the lens (depth 0).

        A ray starting in the solid that unobserved space renders as meets no surface
        crossing and would read "free". Maps built with regions left out
        (`ScanConfig.exclude_boxes`, recorded in the metadata) therefore read such views as
        blocked (0, "nearer than depth_min"); other maps render as before."""
        return bool(self.metadata.get("exclude_boxes")) and self.observed is not None

    def _blocked(self, renderer: FastDepthRenderer, X_WC: Poses, group: int = 1) -> np.ndarray:
        """(N / group,) bool: views (or rig groups) with a camera inside unobserved space."""
        inside = renderer.cameras_in_solid(X_WC)
        return np.asarray(inside.reshape(-1, group).any(axis=1))

    def render_depth(
        self, X_WC: Poses, camera_config: PinholeCameraConfig, num_threads: Optional[int] = None
    ) -> np.ndarray:
        """(N, 4, 4) poses -> (N, h, w) float32 numpy z-depth (accelerated renderer)."""
        renderer = self.renderer  # One consistent snapshot for the whole batch.
        rendered, _ = renderer.render(X_WC, camera_config, num_threads)
        depth = rendered.detach().cpu().numpy().astype(np.float32)
        if self.blocks_inside_unobserved:
            depth[self._blocked(renderer, X_WC)] = 0.0
        return depth

    def render_min_depth(
        self,
        X_WC: Poses,
        camera_config: PinholeCameraConfig,
        num_threads: Optional[int] = None,
        group: int = 1,
        bound: Optional[npt.ArrayLike] = None,
    ) -> np.ndarray:
        """(N, 4, 4) poses -> (N,) minimum depth of each image (FastDepthRenderer), equal to
        the minimum of `render_depth`'s images but without rendering them whole; per group of
        `group` poses, and no more than `bound`, as FastDepthRenderer.render_min_depth."""
        renderer = self.renderer
        mins = renderer.render_min_depth(X_WC, camera_config, num_threads, group, bound)
        if self.blocks_inside_unobserved:
            mins = np.where(self._blocked(renderer, X_WC, group), 0.0, mins)
        return mins

    def render_min_range(
        self,
        X_WC: Poses,
        camera_config: PinholeCameraConfig,
        num_threads: Optional[int] = None,
        group: int = 1,
        bound: Optional[npt.ArrayLike] = None,
    ) -> np.ndarray:
        """(N, 4, 4) poses -> (N,) minimum range (distance along the ray) of each image
        (FastDepthRenderer.render_min_range; `group` and `bound` as there)."""
        renderer = self.renderer
        mins = renderer.render_min_range(X_WC, camera_config, num_threads, group, bound)
        if self.blocks_inside_unobserved:
            mins = np.where(self._blocked(renderer, X_WC, group), 0.0, mins)
        return mins

    @torch.no_grad()
    def render_color(
        self,
        X_WC: Poses,
        camera_config: PinholeCameraConfig,
        num_threads: Optional[int] = None,
        chunk: int = 1 << 16,
    ) -> np.ndarray:
        """(N, 4, 4) poses -> (N, h, w, 3) float32 RGB in [0, 1]: the map's colour at the
        surface each pixel renders (`render_depth`), black where it renders none. For
        display and colour checks; the safety filter never reads it."""
        depth = self.render_depth(X_WC, camera_config, num_threads)
        rays = np.asarray(camera_config.pixel_rays(), np.float64).reshape(-1, 3)  # unit z.
        X = np.asarray(X_WC, np.float64).reshape(-1, 4, 4)
        out = np.zeros(depth.shape + (3,), np.float32)
        for n in range(len(X)):
            d = depth[n].reshape(-1)
            hit = np.isfinite(d) & (d > 0)
            points = (rays[hit] * d[hit, None]) @ X[n, :3, :3].T + X[n, :3, 3]
            colors = np.empty((len(points), 3), np.float32)
            for k in range(0, len(points), chunk):
                p = torch.as_tensor(points[k : k + chunk], dtype=torch.float32, device=self.device)
                colors[k : k + chunk] = self.field.query_color(p).cpu().numpy()
            out[n].reshape(-1, 3)[hit] = colors
        return out

    @torch.no_grad()
    def density(self, points: Union[npt.ArrayLike, torch.Tensor]) -> np.ndarray:
        """Density sigma (1/m) at (..., 3) world points (numpy or tensor) -> numpy."""
        p = torch.as_tensor(np.asarray(points), dtype=torch.float32, device=self.device)
        return self.field.query_density(p).cpu().numpy()

    @torch.no_grad()
    def sdf(self, points: Union[npt.ArrayLike, torch.Tensor]) -> np.ndarray:
        """Signed distance (m) at (..., 3) world points -> numpy."""
        p = torch.as_tensor(np.asarray(points), dtype=torch.float32, device=self.device)
        return self.field.query_sdf(p).cpu().numpy()
