"""Accelerated depth rendering: empty-space skipping + sphere tracing + closed-form band
integration.

The result is the same volume-rendering integral as `volume_render.render_depth_full` (expected ray
termination under the VolSDF density), computed with far fewer field evaluations:

1. Empty-space skipping. A cell of the SDF grid is *active* when any of its 8 corner values is
   below `band` (= `BAND_BETAS` * beta); since trilinear interpolation is a convex combination
   of the corners, the SDF inside an inactive cell stays above band, and the NeuS opacity a
   ray can collect there is below exp(-BAND_BETAS) (~1e-4): negligible. `skip[c]` holds the
   Chebyshev (L-inf)
   distance in cells from cell c to the nearest active cell; a ray inside c can advance
   (skip[c] - 1) voxels in any direction without touching an active cell.
2. Sphere tracing inside active cells far from the surface: steps of `gain * (s - margin)`.
3. Near the surface, fixed steps of ~2.5 beta (at most half a voxel). Every step, of either
   kind, adds the segment's NeuS opacity and weight centroid in closed form assuming the SDF
   linear along the segment, so no opacity is dropped and the quadrature is exact for planes
   (see render.composite).
4. The ray stops once its transmittance drops below `MIN_TRANSMITTANCE`.

Before step 1, pixels are grouped in tiles of `FastRenderConfig.tile` x tile pixels. Each
tile's ray bundle (its mean ray and the largest angular offset of a pixel ray from it) is
marched once through the skip grid as a cone: at depth t the bundle lies within rho * t of the
axis, so it may advance while the skip distance exceeds that radius. Every pixel of the tile
then starts at that conservative depth (only inactive cells lie before it), which saves the
per-pixel skip steps through the open room.

Two implementations of the same algorithm: the compiled C kernel (kernel.py, CPU, the default
where the extension is built, which installing the package does) and a vectorised PyTorch one
(any device; the CUDA path).
"""

import dataclasses
from dataclasses import dataclass
from typing import Any, Optional, Sequence

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F

from nerfcbf_drake.nerf import kernel
from nerfcbf_drake.nerf.blocks import RenderBlocks
from nerfcbf_drake.nerf.kernel import MarchSettings
from nerfcbf_drake.nerf.map_field import MapField, RenderSnapshot
from nerfcbf_drake.nerf.volume_render import (
    HIT_OPACITY,
    finalize_depth,
    pixel_rays_tensor,
    segment_alpha,
    segment_fraction,
    world_rays,
)
from nerfcbf_drake.sensing.camera import PinholeCameraConfig

BAND_BETAS = 9.0  # Cells with SDF below this many beta somewhere are active.
MIN_TRANSMITTANCE = 5e-3  # A ray stops once less than this fraction of it survives.
SKIP_CAP = 24  # cells; largest empty-space distance stored (24 * 4 cm ~ 1 m jumps).
# `update_skip_grid` rebuilds the whole grid when its box would cover this share of it.
FULL_REBUILD_FRACTION = 0.6
STORAGES = ("dense", "blocks")  # FastRenderConfig.storage


@dataclass
class FastRenderConfig:
    """Step-size controls of the accelerated renderer."""

    band_step_betas: float = 3.5  # near-surface step, in units of beta (at most half a voxel).
    gain: float = 1.0  # sphere-tracing step = gain * (sdf - margin); < 1 tolerates |grad| > 1.
    margin_betas: float = 0.0  # sphere tracing aims this many beta short of the surface.
    max_step_voxels: float = 2.0  # longest step inside active cells, in voxels (thin parts).
    backend: str = "auto"  # "auto" (C kernel on CPU if available, else torch), "c", "torch".
    tile: int = 4  # pixels per tile side sharing a cone-marched start depth (1: off).
    # What the C kernel reads of a dense field's snapshot: "dense" (the snapshot grid) or
    # "blocks" (`blocks.RenderBlocks`: 8^3 blocks near surfaces, constant ones shared; the same
    # depths bit for bit). A field on blocks always renders from its blocks.
    storage: str = "dense"

    def __post_init__(self):
        if self.storage not in STORAGES:
            raise ValueError(
                f"FastRenderConfig.storage must be one of {', '.join(STORAGES)}, "
                f"got {self.storage!r}"
            )


def _cell_min(sdf):
    """(nz, ny, nx) vertex SDF (numpy) -> (nz-1, ny-1, nx-1) minimum over each cell's 8
    corners (exact: the same values as the max-pool of the negated grid)."""
    m = np.minimum(sdf[:-1], sdf[1:])
    m = np.minimum(m[:, :-1], m[:, 1:])
    return np.minimum(m[:, :, :-1], m[:, :, 1:])


def build_skip_grid(sdf: torch.Tensor, band: float, cap: int = SKIP_CAP) -> torch.Tensor:
    """Chebyshev distance in cells to the nearest active cell.

    Args:
        sdf: (1, 1, nz, ny, nx) vertex SDF tensor.
        band: SDF threshold (m) below which a cell is active.
        cap: largest distance stored.

    Returns:
        (nz-1, ny-1, nx-1) uint8 tensor on sdf's device.
    """
    with torch.no_grad():
        if sdf.device.type == "cpu" and kernel.available():
            active = _cell_min(sdf[0, 0].numpy()) <= band
            return torch.from_numpy(kernel.chessboard_distance(active, cap))
        cell_min = -F.max_pool3d(-sdf, kernel_size=2, stride=1)
        reached = (cell_min <= band).float()
        dist = torch.full_like(reached, float(cap))
        dist[reached > 0] = 0.0
        for k in range(1, cap):
            # Separable 3x3x3 max-dilation: one more ring of cells reached per pass.
            reached = F.max_pool3d(reached, (3, 1, 1), 1, (1, 0, 0))
            reached = F.max_pool3d(reached, (1, 3, 1), 1, (0, 1, 0))
            reached = F.max_pool3d(reached, (1, 1, 3), 1, (0, 0, 1))
            newly = (reached > 0) & (dist == cap)
            if not newly.any():
                break
            dist[newly] = float(k)
        return dist[0, 0].to(torch.uint8)


def _bounds(mask):
    """Per axis, the (first, last) index where the 3-D bool array is set; None if nowhere."""
    out = []
    for axis in range(3):
        rest = tuple(a for a in range(3) if a != axis)
        hit = np.flatnonzero(mask.any(axis=rest))
        if hit.size == 0:
            return None
        out.append((int(hit[0]), int(hit[-1])))
    return out


def _box(bounds, pad, shape):
    """Slices of `bounds` widened by `pad` on each side and clipped to `shape`."""
    return tuple(
        slice(max(lo - pad, 0), min(hi + pad, n - 1) + 1) for (lo, hi), n in zip(bounds, shape)
    )


def update_skip_grid(
    old_sdf: np.ndarray, old_skip: np.ndarray, sdf: np.ndarray, band: float, cap: int = SKIP_CAP
) -> tuple[np.ndarray, int]:
    """The skip grid of `sdf` from that of an earlier snapshot, recomputing only the changed
    region; equal to `build_skip_grid(sdf, band, cap)` (CPU, C kernel).

    Only the cells touching a changed vertex can change activity. A cell whose activity
    flipped changes the capped distance only of cells less than `cap` cells from it (beyond,
    the distance through it is >= cap either way), and those cells' distances depend only on
    active cells less than `cap` cells from them. So the distance transform runs on the
    bounding box of the flipped cells widened by 2 (cap - 1) cells, and its inner part
    (widened by cap - 1) replaces the old values; the rest is unchanged, exactly.

    Args:
        old_sdf, sdf: (nz, ny, nx) float32 numpy vertex SDFs, before and after.
        old_skip: (nz-1, ny-1, nx-1) uint8 numpy skip grid of old_sdf (not modified).
        band, cap: as `build_skip_grid`.

    Returns:
        (skip, cells): the new uint8 skip grid (`old_skip` itself when nothing flipped) and
        how many cells the distance transform visited (0: none; the full grid's count: as
        much work as a rebuild).
    """
    changed = old_sdf != sdf
    bounds = _bounds(changed)
    if bounds is None:
        return old_skip, 0
    cells_shape = old_skip.shape
    # Cells touching a changed vertex v: v - 1 and v (per axis).
    cells = tuple(
        slice(max(lo - 1, 0), min(hi, n - 1) + 1) for (lo, hi), n in zip(bounds, cells_shape)
    )
    vertices = tuple(slice(c.start, c.stop + 1) for c in cells)
    active_now = _cell_min(sdf[vertices]) <= band
    flipped = active_now != (old_skip[cells] == 0)
    flip_bounds = _bounds(flipped)
    if flip_bounds is None:
        return old_skip, 0
    flip_bounds = [(lo + c.start, hi + c.start) for (lo, hi), c in zip(flip_bounds, cells)]
    inner = _box(flip_bounds, cap - 1, cells_shape)
    outer = _box(flip_bounds, 2 * (cap - 1), cells_shape)
    if np.prod([o.stop - o.start for o in outer]) >= FULL_REBUILD_FRACTION * old_skip.size:
        # Flips spread over the view (a keyframe's fusion and refinement, usually): the box
        # is most of the grid, and a rebuild saves the copy.
        distance = kernel.chessboard_distance(_cell_min(sdf) <= band, cap)
        return distance, int(distance.size)
    outer_vertices = tuple(slice(o.start, o.stop + 1) for o in outer)
    distance = kernel.chessboard_distance(_cell_min(sdf[outer_vertices]) <= band, cap)
    skip = old_skip.copy()
    skip[inner] = distance[
        tuple(slice(i.start - o.start, i.stop - o.start) for i, o in zip(inner, outer))
    ]
    return skip, int(distance.size)


def solid_unobserved(
    sdf: torch.Tensor, observed: Optional[torch.Tensor], truncation: float
) -> torch.Tensor:
    """The (1, 1, nz, ny, nx) SDF with every unobserved vertex set to -truncation (a copy;
    `sdf` itself when `observed` is None: nothing to mask)."""
    if observed is None:
        return sdf
    out = sdf.detach().clone()
    out[0, 0][~observed.to(out.device)] = -float(truncation)
    return out


def close_faces(
    sdf: torch.Tensor, closed: Optional[np.ndarray | Sequence], truncation: float
) -> torch.Tensor:
    """The (1, 1, nz, ny, nx) SDF with the outermost vertex layer of every closed face of the
    grid box set to -truncation (a copy; `sdf` itself when no face is closed).

    `closed` is (3, 2) bools, [axis x/y/z][low/high face]: a face behind which the scene goes
    on (a map cut out of a larger scene, `NerfMap.closed_faces`). Beyond such a face nothing is
    known, and unknown is occupied: rays stop there as at a wall, where they would otherwise
    leave the grid into "free" space."""
    if closed is None or not np.any(closed):
        return sdf
    out = sdf.detach().clone()
    grid = out[0, 0]  # (z, y, x)
    t = -float(truncation)
    for axis, dim in ((0, 2), (1, 1), (2, 0)):
        for side, index in ((0, 0), (1, -1)):
            if closed[axis][side]:
                grid.select(dim, index).fill_(t)
    return out


def _pose_batch(X_WC):
    """Camera poses as an (N, 4, 4) batch: a tensor stays a tensor, anything else float64."""
    X = X_WC if torch.is_tensor(X_WC) else np.asarray(X_WC, np.float64)
    return X[None] if X.ndim == 2 else X


def _numpy(X):
    return X.detach().cpu().numpy() if torch.is_tensor(X) else X


class FastDepthRenderer:
    """Renders expected z-depth images of a field at batches of camera poses, fast.

    The renderer keeps a snapshot of the field (`MapField.render_snapshot`: its SDF and skip
    grid, unobserved space solid, `nerf.observed`: rays stop where the observed space ends);
    call `refresh()` after the field changes (online mapping does this after each map
    update). The snapshot is what tracking aligns to (`field_sdf_at`) and what the
    unknown-space checks read (`observed_weight`, `cameras_in_solid`), whatever the storage:
    a dense field's is a copy of its grid (the torch backend or the C kernel), a block
    field's its blocks (`RenderBlocks.from_grid`, the C kernel only).
    """

    def __init__(
        self,
        field: MapField,
        config: Optional[FastRenderConfig] = None,
        observed: Optional[torch.Tensor] = None,
        previous: Optional["FastDepthRenderer"] = None,
        closed_faces: Optional[npt.ArrayLike] = None,
        freeze: bool = False,
    ):
        """`field`: a `map_field.MapField`. `observed`: the map's observed mask beside the
        field (`NerfMap.observed`; None for a field that keeps its own). `freeze`: the
        snapshot must be a frozen copy (online mapping changes the field in place;
        `NerfMap.frozen_snapshots`); a field whose snapshot is a copy anyway ignores it."""
        self.field = field
        self.freeze = bool(freeze)
        self.config = config or FastRenderConfig()
        self.observed = observed
        # (3, 2) bools: the grid faces behind which the scene goes on (`close_faces`).
        self.closed_faces = None if closed_faces is None else np.asarray(closed_faces, bool)
        self.refresh(previous)

    @property
    def backend(self) -> str:
        """ "c" or "torch": what `render` will use."""
        choice = self.config.backend
        if choice == "torch" or self.field.device.type != "cpu":
            return "torch"
        if choice == "c":
            if not kernel.available():
                raise RuntimeError(f"C kernel unavailable: {kernel.unavailable_reason()}")
            return "c"
        return "c" if kernel.available() else "torch"

    def refresh(self, previous: Optional["FastDepthRenderer"] = None) -> None:
        """Snapshots the field (`MapField.render_snapshot`) and rebuilds the skip grid.

        With `previous` (an earlier snapshot of the same field, e.g. the map's last commit)
        only the region that changed since is rebuilt (`update_skip_grid`, the block
        snapshot's update: the same grid as a rebuild, at a cost that follows the change)."""
        self.snapshot: RenderSnapshot = self.field.render_snapshot(
            self.config,
            self.observed,
            self.closed_faces,
            None if previous is None else previous.snapshot,
            self.freeze,
            lambda: self.backend,  # Asked only where it matters (it raises for a missing "c").
        )
        self._rays_cache: dict[tuple, Any] = {}

    # What the snapshot holds, by the names its readers use.
    @property
    def origin(self) -> torch.Tensor:
        """(3,) world position of the snapshot's vertex (0, 0, 0) (a map's window may move
        after the snapshot, `nerf.window`)."""
        return self.snapshot.origin

    @property
    def band(self) -> float:
        return self.snapshot.band

    @property
    def skip_cells(self) -> Optional[int]:
        """Cells the skip update visited (None: a full rebuild)."""
        return self.snapshot.skip_cells

    @property
    def blocks(self) -> Optional[RenderBlocks]:
        """The kernel's block storage (`blocks.RenderBlocks`), or None: the dense arrays."""
        return self.snapshot.blocks

    @property
    def field_sdf(self) -> Optional[torch.Tensor]:
        """The dense snapshot of the SDF as the field holds it (None on blocks)."""
        return self.snapshot.field_sdf

    @property
    def field_view(self) -> Any:
        """The block field the snapshot reads (None for a dense field)."""
        return self.snapshot.field_view

    @property
    def _sdf(self):
        return self.snapshot.sdf

    @property
    def _skip(self):
        return self.snapshot.skip

    @property
    def _sdf_np(self):
        return self.snapshot.sdf_np

    @property
    def _skip_np(self):
        return self.snapshot.skip_np

    @property
    def _grid(self) -> tuple[Any, Any]:
        """(sdf, skip) as the C kernel takes them: the dense snapshot, or its blocks."""
        return self.snapshot.kernel_grid

    def march_settings(self, camera_config: PinholeCameraConfig) -> MarchSettings:
        """The marcher's settings for this field and camera (both backends read them)."""
        fc, c = self.field.config, self.config
        origin = self.origin.cpu().numpy().astype(np.float64)
        return MarchSettings(
            origin=tuple(float(v) for v in origin),
            voxel_size=float(fc.voxel_size),
            beta=float(fc.beta),
            truncation=float(fc.truncation),
            t_near=float(camera_config.near_clip),
            t_far=float(camera_config.depth_max * 1.05),
            band_step=float(min(c.band_step_betas * fc.beta, 0.5 * fc.voxel_size)),
            gain=float(c.gain),
            min_transmittance=MIN_TRANSMITTANCE,
            margin=float(c.margin_betas * fc.beta),
            max_step=float(c.max_step_voxels * fc.voxel_size),
            band=float(BAND_BETAS * fc.beta),
        )

    def _rays(self, camera_config, device):
        key = (
            camera_config.width,
            camera_config.height,
            camera_config.fx,
            camera_config.fy,
            camera_config.cx,
            camera_config.cy,
            str(device),
        )
        if key not in self._rays_cache:
            self._rays_cache[key] = pixel_rays_tensor(camera_config, device)
        return self._rays_cache[key]

    def _bundles(self, camera_config):
        """The pixel tiles' ray bundles (kernel.tile_bundles), or None without tiles."""
        if self.config.tile <= 1:
            return None
        key = (
            "bundles",
            self.config.tile,
            camera_config.width,
            camera_config.height,
            camera_config.fx,
            camera_config.fy,
            camera_config.cx,
            camera_config.cy,
        )
        if key not in self._rays_cache:
            rays = self._rays(camera_config, "cpu").numpy()
            self._rays_cache[key] = kernel.tile_bundles(rays, camera_config.shape, self.config.tile)
        return self._rays_cache[key]

    def _tile_start_torch(self, X, o, camera_config, s):
        """Per ray, its tile's conservative start depth (the C kernel's cone_start).

        Args:
            X: (N, 4, 4) float32 poses; o: (N, 3) camera centres relative to the grid origin.

        Returns:
            (N * h * w,) start depths, or None without tiles.
        """
        bundles = self._bundles(camera_config)
        if bundles is None:
            return None
        dev = X.device
        tile, (h, w) = self.config.tile, camera_config.shape
        b = torch.tensor(bundles, device=dev)  # A copy: the cached array is read-only.
        axis = torch.cat([b[:, :2], torch.ones_like(b[:, :1])], dim=1)
        n, nt = X.shape[0], b.shape[0]
        d = torch.einsum("nij,tj->nti", X[:, :3, :3], axis).reshape(-1, 3)
        oo = o[:, None].expand(n, nt, 3).reshape(-1, 3)
        rho = b[:, 2].repeat(n)
        vox, t_near, t_far = s.voxel_size, s.t_near, s.t_far
        dn = d.norm(dim=1)
        inv_den, min_dt = 1.0 / (dn + rho), 0.25 * vox / dn
        nz, ny, nx = self._sdf.shape[2:]
        cell_dims = torch.tensor([nx - 2, ny - 2, nz - 2], device=dev)
        skip_flat = self._skip.reshape(-1).long()
        t = torch.full((n * nt,), t_near, device=dev)
        active = torch.arange(n * nt, device=dev)
        while active.numel() > 0:
            ta = t[active]
            q = (oo[active] + ta[:, None] * d[active]) * (1.0 / vox)
            cell = torch.minimum(q.floor().long().clamp_min(0), cell_dims)
            k = skip_flat[(cell[:, 2] * (ny - 1) + cell[:, 1]) * (nx - 1) + cell[:, 0]]
            dt = ((k - 1).float() * vox - rho[active] * ta) * inv_den[active]
            go = dt >= min_dt[active]
            active = active[go]
            t[active] = ta[go] + dt[go]
            active = active[t[active] < t_far]
        v, u = torch.meshgrid(
            torch.arange(h, device=dev), torch.arange(w, device=dev), indexing="ij"
        )
        tile_of_pixel = ((v // tile) * (-(-w // tile)) + u // tile).reshape(-1)
        return t.reshape(n, nt)[:, tile_of_pixel].reshape(-1)

    def render(
        self,
        X_WC: npt.ArrayLike | torch.Tensor,
        camera_config: PinholeCameraConfig,
        num_threads: Optional[int] = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, 4, 4) poses -> (N, h, w) float32 depth (sensor conventions), and opacity.

        Returns torch tensors on the field's device.
        """
        X = _pose_batch(X_WC)
        shape = (X.shape[0],) + camera_config.shape
        if self.backend == "c":
            rays = self._rays(camera_config, "cpu").numpy()
            threads = num_threads or torch.get_num_threads()
            depth, acc = kernel.render_depth(
                *self._grid,
                self.march_settings(camera_config),
                _numpy(X),
                rays,
                threads,
                image_shape=camera_config.shape,
                tile=self.config.tile,
                bundles=self._bundles(camera_config),
            )
            # render.finalize_depth's conventions, in place in numpy: on a loaded 2-core
            # machine torch's threaded elementwise ops cost ~100 ms on 10 views.
            with np.errstate(invalid="ignore"):
                depth[(acc < HIT_OPACITY) | ~np.isfinite(depth)] = np.inf
                depth[depth > camera_config.depth_max] = np.inf
                depth[depth < camera_config.depth_min] = 0.0
            return (torch.from_numpy(depth).reshape(shape), torch.from_numpy(acc).reshape(shape))
        depth_t, acc_t = self._render_torch(X, camera_config)
        depth_t = finalize_depth(depth_t.reshape(-1), acc_t.reshape(-1), camera_config)
        return depth_t.reshape(shape), acc_t.reshape(shape)

    @property
    def has_observed(self) -> bool:
        """Whether the map tells observed from unobserved space (an `observed` grid, or a map
        on blocks, which keeps its observed bits in the blocks)."""
        return self.snapshot.has_observed

    def observed_weight(self, points: npt.ArrayLike | torch.Tensor) -> torch.Tensor:
        """(N,) trilinear share of observed SDF vertices around world points (N, 3) (a
        tensor): 1 where all eight neighbours are observed (the snapshot's SDF there is a
        measurement), less next to unobserved space, 0 deep inside it and outside the grid;
        1 everywhere for a map that does not tell observed space apart."""
        return self.snapshot.observed_weight(torch.as_tensor(points))

    def cameras_in_solid(self, X_WC: npt.ArrayLike | torch.Tensor) -> np.ndarray:
        """(N,) bool: whether each camera centre lies where the rendered snapshot is solid
        (SDF < 0), e.g. in unobserved space. A ray that starts there meets no surface
        crossing and renders as free; `NerfMap` reads such views as blocked instead."""
        return self.snapshot.cameras_in_solid(_numpy(_pose_batch(X_WC)))

    def render_min_depth(
        self,
        X_WC: npt.ArrayLike | torch.Tensor,
        camera_config: PinholeCameraConfig,
        num_threads: Optional[int] = None,
        group: int = 1,
        bound: Optional[npt.ArrayLike] = None,
    ) -> np.ndarray:
        """(N, 4, 4) poses -> (N,) float64 minimum depth of each image, as `cbf.min_depth`
        reads the image `render` would give (depth_max where nothing is hit, 0 nearer than
        depth_min), and exactly equal to it.

        This is all the visual CBF needs from a candidate's image. The C kernel finds it by
        branch and bound over pixel tiles: tiles are rendered in order of their conservative
        start depth (a lower bound on every depth in the tile), the search stops at the first
        tile whose bound reaches the best depth found, and a ray is abandoned once it can only
        end beyond that depth. The torch backend renders the images and takes their minimum.

        `group` > 1: (N / group,) minima, each over the images of `group` consecutive poses
        (a rig's cameras at one candidate), searched together with one best-so-far. `bound`
        ((N / group,)): each result is min(bound, the minimum), and the search starts from
        the bound (`kernel.render_min_depth`).
        """
        return self._min_query(X_WC, camera_config, num_threads, False, group, bound)

    def render_min_range(
        self,
        X_WC: npt.ArrayLike | torch.Tensor,
        camera_config: PinholeCameraConfig,
        num_threads: Optional[int] = None,
        group: int = 1,
        bound: Optional[npt.ArrayLike] = None,
    ) -> np.ndarray:
        """(N, 4, 4) poses -> (N,) float64 minimum *range* (distance along the pixel ray) of
        each image, with render_min_depth's pixel rules (depth_max where nothing is hit, 0
        nearer than depth_min, both read on the range); `group` and `bound` as there.

        The C kernel measures depth in units of the ray direction it is given: given unit-length
        pixel rays its t is the range. The tiles' cone bundles stay those of the unit-z rays:
        their start depths are z-depths, at most the ranges of the pixels, so they remain
        conservative starts and lower bounds (the branch and bound stays exact). The torch
        backend renders the images.
        """
        return self._min_query(X_WC, camera_config, num_threads, True, group, bound)

    def _unit_rays(self, camera_config):
        rays_z = self._rays(camera_config, "cpu").numpy()
        key = (
            "unit",
            camera_config.width,
            camera_config.height,
            camera_config.fx,
            camera_config.fy,
            camera_config.cx,
            camera_config.cy,
        )
        if key not in self._rays_cache:
            unit = rays_z / np.linalg.norm(rays_z, axis=1, keepdims=True)
            self._rays_cache[key] = np.ascontiguousarray(unit, np.float32)
        return self._rays_cache[key]

    def _min_query(self, X_WC, camera_config, num_threads, use_range, group, bound):
        X = _pose_batch(X_WC)
        group = int(group)
        if group < 1 or X.shape[0] % group:
            raise ValueError(f"cannot split {X.shape[0]} poses into groups of {group}")
        if self.backend == "c":
            rays = (
                self._unit_rays(camera_config)
                if use_range
                else self._rays(camera_config, "cpu").numpy()
            )
            mins, _ = kernel.render_min_depth(
                *self._grid,
                self.march_settings(camera_config),
                _numpy(X),
                rays,
                num_threads or torch.get_num_threads(),
                camera_config.shape,
                self.config.tile,
                camera_config.depth_min,
                camera_config.depth_max,
                HIT_OPACITY,
                bundles=self._bundles(camera_config),
                group=group,
                bound=bound,
            )
            return mins.astype(np.float64)
        depth, _ = self.render(X, camera_config, num_threads)
        flat = depth.reshape(depth.shape[0], -1).detach().cpu().numpy().astype(np.float64)
        if use_range:
            rays = self._rays(camera_config, "cpu").numpy()
            # render's pixel rules were applied on z-depth; re-apply them on the range.
            flat = flat * np.linalg.norm(rays, axis=1).astype(np.float64)[None]
        mins = np.minimum(flat, camera_config.depth_max).min(axis=1)
        mins = mins.reshape(-1, group).min(axis=1)
        if bound is not None:
            # The bound as the kernel reads it (float32).
            mins = np.minimum(mins, np.asarray(bound, np.float32).astype(np.float64))
        return mins

    # -- the same algorithm, vectorised over rays in PyTorch -----------------------------
    def _sdf_at(self, pts):
        return self.field.query_sdf_from(self._sdf, pts, self.origin)

    def field_sdf_at(self, points: torch.Tensor) -> torch.Tensor:
        """The snapshot's SDF as the field holds it (no solid stand-ins) at (..., 3) world
        points: what tracking aligns to (a map on blocks: its frozen copy)."""
        return self.snapshot.field_sdf_at(points)

    @torch.no_grad()
    def render_rays(
        self,
        origins: npt.ArrayLike | torch.Tensor,
        dirs: npt.ArrayLike | torch.Tensor,
        camera_config: PinholeCameraConfig,
        num_threads: int = 1,
        stop_transmittance: Optional[float] = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Expected depth and opacity of arbitrary rays (no sensor conventions applied).

        Args:
            origins, dirs: (R, 3) world ray origins and directions; t is measured in units of
                `dirs` (unit-z camera rays: t is the z-depth).
            camera_config: for the near clip and the far range.
            num_threads: C kernel threads.
            stop_transmittance: rays stop once their transmittance falls below this (default
                MIN_TRANSMITTANCE). With e.g. 0.9 the depth is that of the first 10% of
                opacity: where the map's first surface along the ray begins.

        Returns:
            depth (R,) (inf where no opacity was collected), opacity (R,): torch tensors.
        """
        o = torch.as_tensor(origins, dtype=torch.float32)
        d = torch.as_tensor(dirs, dtype=torch.float32)
        settings = self.march_settings(camera_config)
        if stop_transmittance is not None:
            settings = dataclasses.replace(settings, min_transmittance=float(stop_transmittance))
        if self.backend == "c":
            n = o.shape[0]
            X = np.zeros((n, 4, 4))
            X[:, :3, 2] = d.detach().cpu().numpy()
            X[:, :3, 3] = o.detach().cpu().numpy()
            X[:, 3, 3] = 1.0
            depth, acc = kernel.render_depth(
                *self._grid,
                settings,
                X,
                np.array([[0.0, 0.0, 1.0]], np.float32),
                num_threads or 1,
                image_shape=(1, 1),
                tile=1,
            )
            return torch.from_numpy(depth[:, 0]), torch.from_numpy(acc[:, 0])
        dev = self.field.device
        origin = torch.tensor(settings.origin, dtype=torch.float32, device=dev)
        return self._march_torch(o.to(dev) - origin, d.to(dev), settings, None)

    @torch.no_grad()
    def _render_torch(self, X_WC, camera_config):
        dev = self.field.device
        X = torch.as_tensor(X_WC, dtype=torch.float32, device=dev)
        s = self.march_settings(camera_config)
        origin = torch.tensor(s.origin, dtype=torch.float32, device=dev)
        rays_c = self._rays(camera_config, dev)
        origins, dirs = world_rays(X, rays_c)
        n, npx = dirs.shape[:2]
        o = origins.expand(n, npx, 3).reshape(-1, 3) - origin
        d = dirs.reshape(-1, 3)
        t_tile = self._tile_start_torch(X, X[:, :3, 3] - origin, camera_config, s)
        depth, W = self._march_torch(o, d, s, t_tile)
        return depth.reshape(n, npx), W.reshape(n, npx)

    def _march_torch(self, o, d, s, t_start):
        """Marches rays o + t d (o relative to the grid origin) -> expected depth, opacity."""
        dev = self.field.device
        origin = torch.tensor(s.origin, dtype=torch.float32, device=dev)
        vox, beta, t_near, t_far = s.voxel_size, s.beta, s.t_near, s.t_far
        band_step, gain, t_min = s.band_step, s.gain, s.min_transmittance
        margin, max_step, band = s.margin, s.max_step, s.band
        dn = d.norm(dim=1)
        nz, ny, nx = self._sdf.shape[2:]
        hi = torch.tensor([(nx - 1) * vox, (ny - 1) * vox, (nz - 1) * vox], device=dev)
        inv = 1.0 / torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
        ta, tb = (0.0 - o) * inv, (hi - o) * inv
        t = torch.minimum(ta, tb).amax(dim=1).clamp_min(t_near)
        t1 = torch.maximum(ta, tb).amin(dim=1).clamp_max(t_far)
        if t_start is not None:
            t = torch.maximum(t, t_start)
        T = torch.ones_like(t)
        W = torch.zeros_like(t)
        WT = torch.zeros_like(t)
        skip_flat = self._skip.reshape(-1).long()
        cell_dims = torch.tensor([nx - 2, ny - 2, nz - 2], device=dev)
        active = torch.nonzero((t < t1)).squeeze(1)
        while active.numel() > 0:
            ta_, oa, da, dna, t1a = t[active], o[active], d[active], dn[active], t1[active]
            pts = oa + ta_[:, None] * da
            cell = torch.minimum((pts / vox).floor().long().clamp_min(0), cell_dims)
            k = skip_flat[(cell[:, 2] * (ny - 1) + cell[:, 1]) * (nx - 1) + cell[:, 0]]
            jump = k >= 2
            t_new = ta_.clone()
            t_new[jump] = ta_[jump] + (k[jump] - 1).float() * vox / dna[jump]
            march = ~jump
            if march.any():
                idx = torch.nonzero(march).squeeze(1)
                tm, om, dm, dnm = ta_[idx], oa[idx], da[idx], dna[idx]
                s0 = self._sdf_at(om + tm[:, None] * dm + origin)
                dl = (gain * (s0 - margin)).clamp(band_step, max_step)
                tn = torch.minimum(tm + dl / dnm, t1a[idx])
                dl = (tn - tm) * dnm
                s1 = self._sdf_at(om + tn[:, None] * dm + origin)
                # As the C kernel: segments entirely above the band collect no opacity.
                alpha = segment_alpha(s0, s1, beta) * ((s0 < band) | (s1 < band)).float()
                g = active[idx]
                w = T[g] * alpha
                W[g] += w
                WT[g] += w * (tm + segment_fraction(s0, s1, beta) * (tn - tm))
                T[g] *= 1.0 - alpha
                t_new[idx] = tn
            t[active] = t_new
            keep = (t_new < t1a) & (T[active] > t_min)
            active = active[keep]
        depth = torch.where(W > 0, WT / W.clamp_min(1e-12), torch.full_like(W, float("inf")))
        return depth, W
