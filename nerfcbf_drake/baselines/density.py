"""Point densities sigma(x) (1/m) the baselines read, learned or true, on one scale.

Both baselines read a density through one interface, a `DensityField`: `density(points)` with
points (..., 3) as numpy or torch (torch results keep the autograd graph). Implementations:
  * `GridDensity`: a dense SDF grid read trilinearly and turned into density with the learned
    map's own conversion, sigma = (1 / beta) * sigmoid(-sdf / beta) (`nerf.field.sdf_to_density`,
    same beta; a test checks the two agree), so learned and true densities share one scale;
    `ground_truth_density(scene)` fills one from the true mesh (exact distances with
    `MeshDistance`), the reference every learned density is compared to;
  * `FieldDensity`: wraps the learned map's `query_density`.
"""

import contextlib
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional, Union, overload

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F

from nerfcbf_drake.nerf.field import BUILT_MAP_BETA, FieldConfig

if TYPE_CHECKING:  # Annotations only.
    from nerfcbf_drake.safety.predictors import ObservationPredictor
    from nerfcbf_drake.scenes.scene import Scene

# Points (..., 3) or values (...): numpy in gives numpy out, torch in gives torch out.
Points = Union[np.ndarray, torch.Tensor]

# Density model shared by the ground truth and the learned map (a built map's field,
# `nerf.build.build_field_config`).
DENSITY_BETA = BUILT_MAP_BETA  # meters.
DENSITY_TRUNCATION = FieldConfig.truncation  # meters.
GT_VOXEL = 0.02  # meters; spacing of the ground-truth SDF grid.
GT_SLAB_HALF_HEIGHT = 0.04  # meters; the ground-truth grid covers z0 +- this (planar robots).


@overload
def sdf_to_density(sdf: torch.Tensor, beta: float = DENSITY_BETA) -> torch.Tensor: ...
@overload
def sdf_to_density(sdf: np.ndarray, beta: float = DENSITY_BETA) -> np.ndarray: ...
def sdf_to_density(sdf: Points, beta: float = DENSITY_BETA) -> Points:
    """Point density (1/m) from signed distance (m), numpy or torch: (1/beta) sigmoid(-sdf/beta).

    The learned map's conversion (`nerf.field.sdf_to_density`): 0.5 / beta on the surface,
    1 / beta deep inside, (1 / beta) exp(-d / beta) at a distance d >> beta outside.
    """
    if isinstance(sdf, torch.Tensor):
        return torch.sigmoid(-sdf / beta) / beta
    sdf = np.asarray(sdf, dtype=np.float64)
    return 0.5 * (1.0 + np.tanh(-0.5 * sdf / beta)) / beta  # sigmoid, overflow-free.


def density_at_distance(distance: float, beta: float = DENSITY_BETA) -> float:
    """The density at `distance` meters from a surface (free side), a float."""
    return float(sdf_to_density(np.array([distance]), beta)[0])


def distance_at_density(sigma: float, beta: float = DENSITY_BETA) -> float:
    """Inverse of `density_at_distance`: the distance (m) where the density is sigma (1/m)."""
    x = beta * sigma
    return float(beta * math.log((1.0 - x) / x))


class DensityField:
    """Interface: `density(points)` -> sigma (1/m) with points (..., 3) in meters, world frame.

    Numpy in gives numpy out; torch in gives torch out with gradients where the field allows.
    """

    beta: float = DENSITY_BETA

    def density(self, points: Points) -> Points:
        """sigma (1/m) at points (..., 3): shape (...), numpy or torch like `points`."""
        raise NotImplementedError

    @overload
    def __call__(self, points: torch.Tensor) -> torch.Tensor: ...
    @overload
    def __call__(self, points: np.ndarray) -> np.ndarray: ...
    def __call__(self, points: Points) -> Points:
        return self.density(points)


class GridDensity(DensityField):
    """Density (`sdf_to_density`) of a dense SDF grid read by trilinear interpolation.

    Args:
        sdf: (nz, ny, nx) signed distances (m) at vertices `origin + (i, j, k) * voxel`.
        origin: (3,) world position of vertex (0, 0, 0).
        voxel: grid spacing in meters.
        beta: logistic scale (m).
        truncation: SDF read outside the grid (free space), meters.
    """

    def __init__(
        self,
        sdf: npt.ArrayLike,
        origin: npt.ArrayLike,
        voxel: float,
        beta: float = DENSITY_BETA,
        truncation: float = DENSITY_TRUNCATION,
    ) -> None:
        sdf = np.asarray(sdf, dtype=np.float32)
        if sdf.ndim != 3 or min(sdf.shape) < 2:
            raise ValueError(f"sdf grid must be (nz, ny, nx) with every size >= 2, got {sdf.shape}")
        self.sdf_grid = torch.from_numpy(np.ascontiguousarray(sdf))[None, None]
        self.origin = torch.as_tensor(np.asarray(origin, np.float32))
        self.voxel = float(voxel)
        self.beta = float(beta)
        self.truncation = float(truncation)
        nz, ny, nx = sdf.shape
        self.extent = torch.tensor(
            [(nx - 1) * voxel, (ny - 1) * voxel, (nz - 1) * voxel], dtype=torch.float32
        )

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) corners (m) of the grid."""
        lo = self.origin.numpy().astype(np.float64)
        return lo, lo + self.extent.numpy()

    def sdf(self, points: Points) -> Points:
        """Signed distance (m) at (..., 3) points, numpy or torch."""
        as_numpy = not isinstance(points, torch.Tensor)
        if isinstance(points, torch.Tensor):
            p = points.float()
        else:
            p = torch.as_tensor(np.asarray(points, np.float32))
        shape = p.shape[:-1]
        g = (p.reshape(1, 1, 1, -1, 3) - self.origin) / self.extent * 2.0 - 1.0
        out = F.grid_sample(
            self.sdf_grid, g, mode="bilinear", padding_mode="border", align_corners=True
        ).reshape(-1)
        inside = (g.reshape(-1, 3).abs() <= 1.0).all(dim=-1)
        out = torch.where(inside, out, torch.full_like(out, self.truncation)).reshape(shape)
        return out.detach().numpy().astype(np.float64) if as_numpy else out

    def density(self, points: Points) -> Points:
        return sdf_to_density(self.sdf(points), self.beta)

    @classmethod
    def from_function(
        cls,
        sdf_fn: Callable[[np.ndarray], np.ndarray],
        lo: npt.ArrayLike,
        hi: npt.ArrayLike,
        voxel: float,
        beta: float = DENSITY_BETA,
        truncation: float = DENSITY_TRUNCATION,
    ) -> "GridDensity":
        """Samples an analytic `sdf_fn(points (N, 3)) -> (N,)` on a grid covering [lo, hi]."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        n = np.ceil((hi - lo) / voxel).astype(int) + 1
        axes = [lo[a] + np.arange(n[a]) * voxel for a in range(3)]
        zz, yy, xx = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
        pts = np.stack([xx, yy, zz], axis=-1).reshape(-1, 3)
        sdf = np.clip(sdf_fn(pts), -truncation, truncation).reshape(n[2], n[1], n[0])
        return cls(sdf, lo, voxel, beta, truncation)


class FieldDensity(DensityField):
    """The learned map's density: wraps a field with `query_density` (e.g. `SdfGridField`).

    Online mapping updates the field's SDF grid in place on another thread, which would break
    an autograd graph that holds the grid. `freeze()` takes a detached copy of the grid (under
    the map's lock when given one); torch queries then read that copy, differentiable in the
    points only, until the next `freeze()`. NeRF-Navigation freezes once per plan.
    """

    def __init__(
        self, field_obj: Any, lock: Optional[contextlib.AbstractContextManager[Any]] = None
    ) -> None:
        self.field = field_obj
        self.lock = lock
        config = getattr(field_obj, "config", None)
        self.beta = float(getattr(config, "beta", DENSITY_BETA))
        self._frozen: Any = None  # A detached copy of the field's grid (`freeze`).

    def freeze(self) -> None:
        """Takes a frozen copy of a map's field (`MapField.frozen_sdf`); nothing for a field
        that has no such copy (it only answers `query_density`)."""
        if not hasattr(self.field, "frozen_sdf"):
            return
        with self.lock if self.lock is not None else contextlib.nullcontext():
            self._frozen = self.field.frozen_sdf()

    def density(self, points: Points) -> Points:
        if isinstance(points, torch.Tensor):
            points = points.to(self.field.device)
            if hasattr(self.field, "frozen_sdf"):
                sdf = self._frozen if self._frozen is not None else self.field.frozen_sdf()
                return sdf_to_density(sdf(points), self.beta)
            return self.field.query_density(points)
        p = torch.as_tensor(np.asarray(points, np.float32), device=self.field.device)
        with torch.no_grad():
            return self.field.query_density(p).cpu().numpy().astype(np.float64)


def _unsigned_distance_grid(
    distance: Callable[[np.ndarray], np.ndarray],
    lo: np.ndarray,
    n: Sequence[int],
    voxel: float,
    truncation: float,
    coarse_factor: int = 4,
) -> np.ndarray:
    """Exact distances on a (nz, ny, nx) grid, clamped at `truncation`, skipping far cells.

    A coarse pass (every `coarse_factor` vertices in x and y) bounds the fine ones (distance is
    1-Lipschitz): vertices that cannot be nearer than `truncation` are not computed.
    """
    nx, ny, nz = n
    axes = [lo[a] + np.arange(n[a]) * voxel for a in range(3)]
    cx = axes[0][::coarse_factor]
    cy = axes[1][::coarse_factor]
    zc = np.full(1, 0.5 * (axes[2][0] + axes[2][-1]))
    cyy, cxx = np.meshgrid(cy, cx, indexing="ij")
    coarse_pts = np.stack([cxx.ravel(), cyy.ravel(), np.repeat(zc, cxx.size)], axis=1)
    coarse = distance(coarse_pts).reshape(len(cy), len(cx))
    # Largest distance from a fine vertex to the coarse vertex it maps to.
    reach = math.sqrt(2.0 * (coarse_factor * voxel) ** 2 + (axes[2][-1] - axes[2][0]) ** 2)
    iy = np.minimum(np.round(np.arange(ny) / coarse_factor).astype(int), len(cy) - 1)
    ix = np.minimum(np.round(np.arange(nx) / coarse_factor).astype(int), len(cx) - 1)
    need_xy = coarse[np.ix_(iy, ix)] - reach < truncation  # (ny, nx)
    out = np.full((nz, ny, nx), truncation, dtype=np.float64)
    jj, ii = np.nonzero(need_xy)
    for k in range(nz):
        pts = np.stack([axes[0][ii], axes[1][jj], np.full(len(ii), axes[2][k])], axis=1)
        if len(pts):
            out[k, jj, ii] = np.minimum(distance(pts), truncation)
    return out


def ground_truth_density(
    scene: "Scene",
    z_center: float,
    half_height: float = GT_SLAB_HALF_HEIGHT,
    voxel: float = GT_VOXEL,
    beta: float = DENSITY_BETA,
    truncation: float = DENSITY_TRUNCATION,
    cache_dir: Union[str, Path, None] = None,
) -> GridDensity:
    """The true scene's density on a slab z_center +- half_height around a planar robot.

    The SDF is the exact *unsigned* distance to the mesh (a triangle soup has no inside). In free
    space, where the robot's body points are until it collides, this equals the signed
    distance; inside furniture it reads as free again, like a map that never saw the interior.

    Args:
        scene: a `scene.Scene`.
        z_center: height (m) of the robot's plane.
        cache_dir: if given, the grid is cached there (keyed by the mesh and the parameters).
    """
    from nerfcbf_drake.scenes.mesh_distance import MeshDistance

    lo, hi = scene.bounds
    lo = np.array([lo[0] - 0.1, lo[1] - 0.1, z_center - half_height])
    hi = np.array([hi[0] + 0.1, hi[1] + 0.1, z_center + half_height])
    n = (np.ceil((hi - lo) / voxel).astype(int) + 1).tolist()
    cache = None
    if cache_dir is not None:
        import hashlib

        key = hashlib.sha1()
        key.update(np.ascontiguousarray(scene.vertices).tobytes())
        key.update(np.ascontiguousarray(scene.triangles).tobytes())
        key.update(np.array([z_center, half_height, voxel, truncation]).tobytes())
        cache = Path(cache_dir) / f"gt_sdf_{key.hexdigest()[:16]}.npz"
        if cache.is_file():
            data = np.load(cache)
            return GridDensity(data["sdf"], data["origin"], float(data["voxel"]), beta, truncation)
    distance = MeshDistance(scene.vertices, scene.triangles).distance
    sdf = _unsigned_distance_grid(distance, lo, n, voxel, truncation)
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(cache, sdf=sdf.astype(np.float32), origin=lo, voxel=voxel)
    return GridDensity(sdf, lo, voxel, beta, truncation)


def density_for(
    predictor: "ObservationPredictor",
    scene: "Scene",
    z_center: float,
    cache_dir: Union[str, Path, None] = None,
) -> DensityField:
    """The density a baseline uses with `predictor`: the map's own, or ground truth.

    A learned-map predictor brings its map's density: `predictor.map.field` (the NeRF map's
    `SdfGridField`, differentiable) or a `predictor.field` with `query_density`. Ground-truth
    foresight pairs with the true scene's density (`ground_truth_density`). Any other
    predictor without a density is an error, never silently replaced by ground truth.
    """
    from nerfcbf_drake.safety.predictors import GroundTruthPredictor

    nerf_map = getattr(predictor, "map", None)
    for owner in (nerf_map, predictor):
        field_obj = getattr(owner, "field", None)
        if field_obj is not None and hasattr(field_obj, "query_density"):
            return FieldDensity(field_obj, lock=getattr(owner, "lock", None))
    if isinstance(predictor, GroundTruthPredictor):
        return ground_truth_density(scene, z_center, cache_dir=cache_dir)
    raise ValueError(
        f"{type(predictor).__name__} exposes no density (need `map.field` or "
        "`field` with `query_density`)"
    )


def density_slice(
    density: DensityField,
    lo_xy: Sequence[float] | np.ndarray,
    hi_xy: Sequence[float] | np.ndarray,
    z: float,
    resolution: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Density on a horizontal slice: returns (xs, ys, sigma (len(ys), len(xs)))."""
    xs = np.arange(lo_xy[0], hi_xy[0] + 1e-9, resolution)
    ys = np.arange(lo_xy[1], hi_xy[1] + 1e-9, resolution)
    yy, xx = np.meshgrid(ys, xs, indexing="ij")
    pts = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, z)], axis=1)
    return xs, ys, np.asarray(density(pts)).reshape(len(ys), len(xs))


def mesh_density_slice(
    scene: "Scene",
    lo_xy: Sequence[float] | np.ndarray,
    hi_xy: Sequence[float] | np.ndarray,
    z: float,
    resolution: float,
    beta: float = DENSITY_BETA,
    truncation: float = DENSITY_TRUNCATION,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground-truth density on a horizontal slice straight from exact mesh distances."""
    from nerfcbf_drake.scenes.mesh_distance import MeshDistance

    xs = np.arange(lo_xy[0], hi_xy[0] + 1e-9, resolution)
    ys = np.arange(lo_xy[1], hi_xy[1] + 1e-9, resolution)
    lo = np.array([xs[0], ys[0], z])
    sdf = _unsigned_distance_grid(
        MeshDistance(scene.vertices, scene.triangles).distance,
        lo,
        [len(xs), len(ys), 2],
        resolution,
        truncation,
    )[0]
    return xs, ys, sdf_to_density(sdf, beta)
