"""The neural implicit map: a dense signed-distance grid plus a colour feature grid and decoder.

Geometry is a dense grid of signed-distance values (meters) at the grid vertices, read by
trilinear interpolation. DESIGN.md §6 measured why: on these CPUs a dense grid lookup costs
~18 ms per 100k points against 140-566 ms for tri-planes, hash grids or NICE-SLAM's decoders,
and the depth renderer needs tens of lookups per ray. Appearance is a coarser dense feature grid
decoded by a tiny MLP (used for colour losses, colour tracking and display; the safety filter
never needs it).

Rendering uses the NeuS opacity of SDF segments (render.py), which puts the expected ray
termination on the zero level set at every incidence angle. The point density exposed for
queries, sigma(x) = (1 / beta) * sigmoid(-sdf(x) / beta) (1/m), is the density those weights
imply for a ray meeting the surface head-on: ~0 in free space, 1 / beta inside matter. The
density-CBF ablation and the NeRF-Navigation baseline query it directly.

Grid layout: `sdf` has shape (1, 1, nz, ny, nx) (torch's grid_sample order); vertex (i, j, k)
sits at `origin + (i, j, k) * voxel_size`. Points outside the grid read as free space
(sdf = truncation).

`SdfGridField` is the dense storage of `map_field.MapField`: its observed mask lives beside
it (`NerfMap.observed`), its snapshot for readers is a copy of the grid (`DenseSnapshot`),
keyframes fuse into it with running weights kept beside it (`DenseKeyframeFusion`), and it
grows past its build as a window moving over a block archive (`window.MapWindow`).
"""

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Callable, ClassVar, Optional, Sequence, cast

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F

from nerfcbf_drake.nerf import kernel, sparse_grad
from nerfcbf_drake.nerf.blocks import RenderBlocks
from nerfcbf_drake.nerf.depth_renderer import (
    BAND_BETAS,
    FastRenderConfig,
    build_skip_grid,
    close_faces,
    solid_unobserved,
    update_skip_grid,
)
from nerfcbf_drake.nerf.map_field import CheckpointMismatch, Growth, RenderSnapshot
from nerfcbf_drake.nerf.observed import pack_observed, unpack_observed
from nerfcbf_drake.nerf.train import TrainConfig, fuse_frames
from nerfcbf_drake.nerf.window import MapWindow, WindowMove
from nerfcbf_drake.sensing.camera import PinholeCameraConfig

# The map holding a field (`map.NerfMap`), which imports this module: named as `Any`.
NerfMapLike = Any

# Logistic scale of a built map's field (`nerf.build.build_field_config`, the shipped map):
# sharp, so silhouettes do not blend. The baselines' ground-truth density uses it too, so
# learned and true densities share one scale.
BUILT_MAP_BETA = 0.003  # meters.


@dataclass
class FieldConfig:
    """Resolution and density parameters of the map."""

    voxel_size: float = 0.04  # meters; SDF grid spacing.
    color_voxel_size: float = 0.08  # meters; colour feature grid spacing.
    color_features: int = 8  # channels of the colour feature grid.
    color_hidden: int = 32  # hidden width of the colour decoder MLP.
    padding: float = 0.12  # meters added around the scene bounds.
    truncation: float = 0.12  # meters; SDF values are clamped to [-truncation, truncation].
    beta: float = 0.01  # meters; logistic scale of the SDF-to-opacity conversion.

    def validate(self) -> "FieldConfig":
        if self.voxel_size <= 0 or self.color_voxel_size <= 0:
            raise ValueError("voxel sizes must be positive")
        if not 0 < self.beta < self.truncation:
            raise ValueError("need 0 < beta < truncation")
        return self


def sdf_to_density(sdf: torch.Tensor, beta: float) -> torch.Tensor:
    """Point density (1/m) from signed distance (m): (1/beta) * sigmoid(-sdf/beta)."""
    return torch.sigmoid(-sdf / beta) / beta


class ColorDecoder(torch.nn.Module):
    """Tiny MLP: colour features -> RGB in [0, 1]."""

    def __init__(self, features: int, hidden: int):
        super().__init__()
        self.net = torch.nn.Sequential(
            torch.nn.Linear(features, hidden),
            torch.nn.ReLU(inplace=True),
            torch.nn.Linear(hidden, 3),
        )

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(f))


def _grid_shape(extent, voxel):
    return tuple(int(math.ceil(e / voxel)) + 1 for e in extent)


def grid_layout(
    lo: npt.ArrayLike, hi: npt.ArrayLike, config: FieldConfig
) -> tuple[np.ndarray, tuple[int, ...]]:
    """(origin, (nx, ny, nz)): the (3,) float64 world position of vertex (0, 0, 0) and the
    vertex counts of the SDF grid that an `SdfGridField` over [lo, hi] with `config` holds
    (the bounds plus padding); a block grid of the same vertices uses it too."""
    lo = np.asarray(lo, np.float64) - config.padding
    hi = np.asarray(hi, np.float64) + config.padding
    return lo, _grid_shape(hi - lo, config.voxel_size)


class SdfGridField(torch.nn.Module):
    """Dense SDF grid + colour feature grid + colour decoder, on any torch device (the dense
    `map_field.MapField`)."""

    storage: ClassVar[str] = "dense"
    origin: torch.Tensor  # A buffer: (3,) world position of vertex (0, 0, 0).

    def __init__(
        self,
        lo: Sequence[float] | np.ndarray,
        hi: Sequence[float] | np.ndarray,
        config: Optional[FieldConfig] = None,
        device: str | torch.device = "cpu",
    ):
        """Allocates an empty map (sdf = +truncation everywhere) covering [lo, hi] + padding.

        Args:
            lo, hi: (3,) scene bounds in meters (world frame).
            config: FieldConfig.
            device: torch device for all parameters and computation.
        """
        super().__init__()
        self.config = (config or FieldConfig()).validate()
        c = self.config
        # Kept so that a checkpoint can rebuild exactly this grid.
        self.construct_bounds = ([float(v) for v in lo], [float(v) for v in hi])
        lo, (nx, ny, nz) = grid_layout(lo, hi, c)
        cnx, cny, cnz = _grid_shape(np.asarray(hi, np.float64) + c.padding - lo, c.color_voxel_size)
        self.register_buffer("origin", torch.tensor(lo, dtype=torch.float32))
        self.sdf = torch.nn.Parameter(torch.full((1, 1, nz, ny, nx), c.truncation))
        self.color_grid = torch.nn.Parameter(torch.zeros(1, c.color_features, cnz, cny, cnx))
        self.decoder: torch.nn.Module = ColorDecoder(c.color_features, c.color_hidden)
        self.to(device)

    # -- geometry of the grid ------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return self.sdf.device

    @property
    def grid_shape(self) -> tuple[int, int, int]:
        """(nx, ny, nz) vertex counts of the SDF grid."""
        nz, ny, nx = self.sdf.shape[2:]
        return nx, ny, nz

    def extent_of(self, grid: torch.Tensor, voxel_size: float) -> torch.Tensor:
        """(3,) metric extent (x, y, z) of a (1, C, nz, ny, nx) grid with this spacing."""
        nz, ny, nx = grid.shape[2:]
        return torch.tensor(
            [(nx - 1) * voxel_size, (ny - 1) * voxel_size, (nz - 1) * voxel_size],
            dtype=torch.float32,
            device=grid.device,
        )

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of the SDF grid in meters, numpy float64."""
        lo = self.origin.detach().cpu().numpy().astype(np.float64)
        return lo, lo + self.extent_of(self.sdf, self.config.voxel_size).cpu().numpy()

    def vertex_points(self) -> torch.Tensor:
        """(nz, ny, nx, 3) world coordinates of the SDF grid vertices."""
        nx, ny, nz = self.grid_shape
        v = self.config.voxel_size
        axes = [
            torch.arange(n, device=self.device, dtype=torch.float32) * v + self.origin[a]
            for a, n in enumerate((nx, ny, nz))
        ]
        zz, yy, xx = torch.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
        return torch.stack([xx, yy, zz], dim=-1)

    def _sample(self, grid, voxel_size, points, pad_value, origin=None):
        """Trilinear lookup of `grid` at (..., 3) points -> (..., C); outside reads pad_value.
        `origin` (default the field's) places a snapshot taken before the map's window moved
        (`nerf.window`)."""
        shape = points.shape[:-1]
        extent = self.extent_of(grid, voxel_size)
        origin = self.origin if origin is None else origin
        g = (points.reshape(1, 1, 1, -1, 3) - origin) / extent * 2.0 - 1.0
        sink = sparse_grad.active_sink()
        if (
            sink is not None
            and torch.is_grad_enabled()
            and grid.requires_grad
            and (grid is self.sdf or grid is self.color_grid)
        ):
            # Training: the grid's gradient is recorded sparsely (`nerf.sparse_grad`).
            out = sparse_grad.sample(grid, g, sink)
        else:
            out = F.grid_sample(grid, g, mode="bilinear", padding_mode="border", align_corners=True)
        out = out.reshape(grid.shape[1], -1).t()
        if pad_value is not None:
            inside = (g.reshape(-1, 3).abs() <= 1.0).all(dim=-1, keepdim=True)
            out = torch.where(inside, out, torch.full_like(out, pad_value))
        return out.reshape(*shape, grid.shape[1])

    def sdf_at_vertices(self, index: torch.Tensor) -> torch.Tensor:
        """SDF values (M,) at flat vertex indices (M,) of the (nz, ny, nx) grid; within
        `sparse_grad.collecting`, the gradient is recorded sparsely."""
        sink = sparse_grad.active_sink()
        if sink is not None and torch.is_grad_enabled() and self.sdf.requires_grad:
            return sparse_grad.gather(self.sdf, index, sink)[:, 0]
        return self.sdf.reshape(-1)[index]

    # -- queries -----------------------------------------------------------------------
    def query_sdf(self, points: torch.Tensor) -> torch.Tensor:
        """Signed distance (m) at (..., 3) world points -> (...)."""
        return self.query_sdf_from(self.sdf, points)

    def query_sdf_from(
        self, sdf_grid: torch.Tensor, points: torch.Tensor, origin: Optional[torch.Tensor] = None
    ) -> torch.Tensor:
        """Signed distance from a snapshot `sdf_grid` shaped like `self.sdf` (renderer caches),
        its vertex (0, 0, 0) at `origin` (default the field's)."""
        return self._sample(
            sdf_grid, self.config.voxel_size, points, self.config.truncation, origin
        )[..., 0]

    def query_grid(
        self,
        grid: torch.Tensor,
        points: torch.Tensor,
        pad_value: Optional[float],
        origin: Optional[torch.Tensor] = None,
    ) -> torch.Tensor:
        """Trilinear lookup of a (1, 1, nz, ny, nx) grid on the SDF's vertices (e.g. the
        observed grid as floats) at (..., 3) world points -> (...); outside reads
        `pad_value`; `origin` as in `query_sdf_from`."""
        return self._sample(grid, self.config.voxel_size, points, pad_value, origin)[..., 0]

    def query_density(self, points: torch.Tensor) -> torch.Tensor:
        """Density sigma (1/m) at (..., 3) world points -> (...)."""
        return sdf_to_density(self.query_sdf(points), self.config.beta)

    def query_color(self, points: torch.Tensor) -> torch.Tensor:
        """RGB in [0, 1] at (..., 3) world points -> (..., 3)."""
        features = self._sample(self.color_grid, self.config.color_voxel_size, points, 0.0)
        return self.decoder(features)

    def clamp_(self) -> None:
        """Keeps the SDF inside the truncation band (call after optimiser steps)."""
        with torch.no_grad():
            t = self.config.truncation
            self.sdf.clamp_(-t, t)

    # -- the MapField interface ----------------------------------------------------------
    def frozen_sdf(self) -> Callable[[torch.Tensor], torch.Tensor]:
        """The SDF of a detached copy of the grid at its current origin (`MapField`)."""
        grid, origin = self.sdf.detach().clone(), self.origin.detach().clone()
        return lambda points: self.query_sdf_from(grid, points, origin)

    def has_observed(self, observed: Optional[torch.Tensor]) -> bool:
        """Whether the map keeps an observed mask beside the grid (without one every vertex
        counts as observed: maps saved before the mask existed)."""
        return observed is not None

    def observed_fraction(self, observed: Optional[torch.Tensor]) -> float:
        """Share of the grid's vertices in `observed` (1.0 without a mask)."""
        return 1.0 if observed is None else float(observed.float().mean())

    def render_snapshot(
        self,
        config: FastRenderConfig,
        observed: Optional[torch.Tensor],
        closed_faces: Optional[np.ndarray],
        previous: Optional[RenderSnapshot],
        freeze: bool,
        backend: Callable[[], str],
    ) -> "DenseSnapshot":
        """A copy of the grid, unobserved vertices and closed faces solid (`DenseSnapshot`);
        always a copy, so `freeze` changes nothing."""
        del freeze
        return DenseSnapshot(self, config, observed, closed_faces, previous, backend)

    def check_trainable(self, config: TrainConfig) -> None:
        """Every `TrainConfig` trains a dense grid."""

    def train_config(self, config: TrainConfig, online: bool) -> TrainConfig:
        """`config` as it is: a dense grid trains with every option."""
        del online
        return config

    def eikonal_values(
        self,
        n: int,
        generator: torch.Generator,
        near: Optional[torch.Tensor] = None,
        reach: int = 3,
    ) -> torch.Tensor:
        """(7, n) SDF values of n random inner vertices (around the world points `near`
        within `reach` voxels, where given) and their six neighbours, one gather."""
        sdf = self.sdf[0, 0]
        nz, ny, nx = sdf.shape
        dev = sdf.device
        if near is None:
            k = torch.randint(1, nz - 1, (n,), device=dev, generator=generator)
            j = torch.randint(1, ny - 1, (n,), device=dev, generator=generator)
            i = torch.randint(1, nx - 1, (n,), device=dev, generator=generator)
        else:
            pick = torch.randint(0, len(near), (n,), device=dev, generator=generator)
            base = torch.round((near[pick] - self.origin) / self.config.voxel_size).long()
            offset = torch.randint(-reach, reach + 1, (n, 3), device=dev, generator=generator)
            top = torch.tensor([nx - 2, ny - 2, nz - 2], device=dev)
            i, j, k = torch.minimum((base + offset).clamp(min=1), top).unbind(-1)
        # One lookup of the centres and their six neighbours (flat vertex indices).
        flat = (k * ny + j) * nx + i
        offsets = torch.tensor([0, 1, -1, nx, -nx, nx * ny, -nx * ny], device=dev)
        values = self.sdf_at_vertices((flat[None, :] + offsets[:, None]).reshape(-1))
        return values.reshape(7, n)

    def grower(self, nerf_map: NerfMapLike) -> MapWindow:
        """A dense map grows past its build as a window that moves over a block archive
        (`window.MapWindow`: the grid keeps its size; what leaves it is archived)."""
        return MapWindow(nerf_map)

    def keyframe_fusion(
        self, nerf_map: NerfMapLike, prior_weight: float, max_weight: float, fuse: bool
    ) -> "DenseKeyframeFusion":
        return DenseKeyframeFusion(nerf_map, prior_weight, max_weight, fuse)

    def checkpoint_state(self, observed: Optional[torch.Tensor]) -> dict:
        """The grid's entries: its config, the constructor's bounds (they rebuild the exact
        same grid), its shape, every tensor of the state dict, the observed mask packed."""
        out = {
            "storage": self.storage,
            "field_config": dataclasses.asdict(self.config),
            "construct_lo": self.construct_bounds[0],
            "construct_hi": self.construct_bounds[1],
            "grid_shape": list(self.grid_shape),
            "state_dict": {k: v.detach().cpu().clone() for k, v in self.state_dict().items()},
        }
        if observed is not None:
            out["observed"], out["observed_shape"] = pack_observed(observed)
        return out

    @classmethod
    def from_checkpoint(
        cls, payload: dict, device: str
    ) -> tuple["SdfGridField", Optional[torch.Tensor]]:
        """(field, observed mask or None) of the entries `checkpoint_state` wrote."""
        config = field_config_from(payload["field_config"])
        field = cls(payload["construct_lo"], payload["construct_hi"], config)
        if list(field.grid_shape) != list(payload["grid_shape"]):
            raise CheckpointMismatch("grid shape does not match config")
        field.load_state_dict(payload["state_dict"])
        observed = None
        if "observed" in payload:
            observed = unpack_observed(payload["observed"], payload["observed_shape"])
            if tuple(observed.shape) != tuple(field.sdf.shape[2:]):
                raise CheckpointMismatch(
                    f"observed grid shape {tuple(observed.shape)} does not match the SDF grid"
                )
        field.to(device)
        return field, None if observed is None else observed.to(device)


def field_config_from(entries: dict) -> FieldConfig:
    """The FieldConfig of a checkpoint's `field_config` dict (keys it does not know dropped)."""
    names = {f.name for f in dataclasses.fields(FieldConfig)}
    return FieldConfig(**{k: v for k, v in entries.items() if k in names})


class DenseSnapshot:
    """A dense field's snapshot for readers (`map_field.RenderSnapshot`): a copy of the SDF as
    the field holds it (`field_sdf`, what tracking aligns to), the rendered copy with every
    unobserved vertex and the closed faces solid (`sdf`), and its skip grid. With
    `FastRenderConfig.storage = "blocks"` (C kernel) the rendered copy is held as
    `RenderBlocks` instead (the same depths bit for bit) and only `field_sdf` stays dense.

    With `previous` (the last snapshot of the same field) the skip grid is updated over the
    region that changed since (`update_skip_grid`: the same grid as a rebuild)."""

    field_view = None  # No block field to read: `field_sdf` is the copy.
    band: float  # SDF below which a cell is active (m).
    origin: torch.Tensor  # (3,) world position of the snapshot's vertex (0, 0, 0).

    def __init__(
        self,
        field: SdfGridField,
        config: FastRenderConfig,
        observed: Optional[torch.Tensor],
        closed_faces: Optional[np.ndarray],
        previous: Optional[RenderSnapshot],
        backend: Callable[[], str],
    ):
        fc = field.config
        band = BAND_BETAS * fc.beta
        to_blocks = config.storage == "blocks" and backend() == "c"
        self.field = field
        self.observed = observed
        self._observed_grid: Optional[torch.Tensor] = None
        # The last snapshot of a dense field, when it holds dense arrays to update from.
        old = (
            cast(DenseSnapshot, previous) if getattr(previous, "sdf_np", None) is not None else None
        )
        with torch.no_grad():
            self.field_sdf = field.sdf.detach().clone()
            # The snapshot's own origin: the map's window may move after it (`nerf.window`).
            self.origin = field.origin.detach().clone()
            sdf = solid_unobserved(self.field_sdf, observed, fc.truncation)
            sdf = close_faces(sdf, closed_faces, fc.truncation)
            self.skip_cells: Optional[int] = None
            if (
                old is not None
                and not to_blocks
                and sdf.device.type == "cpu"
                and kernel.available()
                and old.sdf is not None
                and old.sdf.shape == sdf.shape
                and old.band == band
                and torch.equal(old.origin, self.origin)
            ):
                # A dense snapshot with `sdf_np` holds all four arrays.
                assert old.sdf_np is not None and old.skip_np is not None and old.skip is not None
                skip, self.skip_cells = update_skip_grid(
                    old.sdf_np, old.skip_np, sdf[0, 0].numpy(), band
                )
                skip_grid = old.skip if skip is old.skip_np else torch.from_numpy(skip)
            else:
                skip_grid = build_skip_grid(sdf, band)
            self.band = band
            self.sdf: Optional[torch.Tensor] = sdf
            self.skip: Optional[torch.Tensor] = skip_grid
            self.sdf_np: Optional[np.ndarray] = None
            self.skip_np: Optional[np.ndarray] = None
            if sdf.device.type == "cpu":
                self.sdf_np = sdf[0, 0].numpy()
                self.skip_np = skip_grid.numpy()
            self.blocks: Optional[RenderBlocks] = None
            if to_blocks:
                # The blocks replace the dense snapshot: only `field_sdf` (what tracking
                # reads) stays dense, and the next snapshot rebuilds its skip grid whole.
                # The C backend renders CPU fields only, so the numpy arrays exist.
                assert self.sdf_np is not None and self.skip_np is not None
                self.blocks = RenderBlocks.from_dense(self.sdf_np, self.skip_np)
                self.sdf = self.skip = self.sdf_np = self.skip_np = None

    @property
    def kernel_grid(self) -> tuple:
        return (self.sdf_np, self.skip_np) if self.blocks is None else (self.blocks, None)

    @property
    def has_observed(self) -> bool:
        return self.observed is not None

    def field_sdf_at(self, points: torch.Tensor) -> torch.Tensor:
        return self.field.query_sdf_from(self.field_sdf, points, self.origin)

    def observed_weight(self, points: torch.Tensor) -> torch.Tensor:
        if self.observed is None:
            return torch.ones(points.shape[0], dtype=torch.float32, device=points.device)
        if self._observed_grid is None:
            self._observed_grid = self.observed.to(self.field.device, torch.float32)[None, None]
        with torch.no_grad():
            return self.field.query_grid(self._observed_grid, points.float(), 0.0, self.origin)

    def cameras_in_solid(self, X_WC: np.ndarray) -> np.ndarray:
        fc = self.field.config
        if self.blocks is not None:
            grid = (X_WC[:, :3, 3] - self.origin.cpu().numpy()) / fc.voxel_size
            return self.blocks.sdf_at(grid, fc.truncation) < 0
        assert self.sdf is not None  # Dense: the rendered copy is kept.
        p = torch.as_tensor(np.asarray(X_WC[:, :3, 3], np.float32), device=self.sdf.device)
        with torch.no_grad():
            return (self.field.query_sdf_from(self.sdf, p, self.origin) < 0).cpu().numpy()


class DenseKeyframeFusion:
    """Keyframe fusion into a dense map (`map_field.KeyframeFusion`): projective fusion into
    the grid (C kernel, ~5 ms) with running weights kept here, one per vertex, and the map's
    observed mask carved with what each keyframe observed.

    The weights start at `prior_weight` per observed vertex (what the pretrained map counts
    for) and 0 where nothing was observed, so the first frame that sees a vertex sets its
    distance outright. `fuse` False: keyframes only mark what they observed."""

    def __init__(self, nerf_map: NerfMapLike, prior_weight: float, max_weight: float, fuse: bool):
        self.map = nerf_map
        self.prior_weight = float(prior_weight)
        self.max_weight = float(max_weight)
        self.fuse_keyframes = bool(fuse)
        self.weights: Optional[torch.Tensor] = None
        self._weights_cover_observed = False  # Weights 0 exactly where nothing was observed.

    def fuse(
        self,
        depth: np.ndarray,
        X_WC: np.ndarray,
        camera_config: PinholeCameraConfig,
        free_depth: float,
    ) -> None:
        """With `free_depth`, the keyframe's no-return pixels also open the space they cross
        that nothing had observed (weight 0), and only that (`fuse_frames(free_unseen_only=
        True)`): a ray that returns nothing passes beside thin things (poles) whose vertices
        project into its pixel, and must not erase what the map holds."""
        m = self.map
        X = np.asarray(X_WC)[None]
        if self.fuse_keyframes:
            if self.weights is None:
                self.weights = torch.full(m.field.sdf.shape[2:], self.prior_weight, device=m.device)
                self._weights_cover_observed = m.observed is not None
                if m.observed is not None:
                    # Unobserved vertices hold no evidence (+truncation by default): the
                    # first frame that sees them sets their distance outright.
                    self.weights[~m.observed.to(m.device)] = 0.0
            self.weights = fuse_frames(
                m.field,
                depth[None],
                X,
                camera_config,
                weights=self.weights,
                max_weight=self.max_weight,
                free_depth=free_depth,
                free_unseen_only=True,
            )
        if m.observed is not None:
            # What this keyframe saw is known from now on (renders: after the commit).
            if self.weights is not None and self._weights_cover_observed:
                # The vertices this fusion updated are those `observe` would mark (the same
                # kernel on the same frame; an unobserved vertex starts at weight 0 and gains
                # > 0), so the fused weights say it without a second fusion.
                m.observed = m.observed.to(m.device) | (self.weights > 0)
            else:
                m.observe(depth[None], X, camera_config, free_depth=free_depth)

    def assume_free(self, near: torch.Tensor, start: Sequence[int]) -> int:
        field = self.map.field
        x0, y0, z0 = start
        nz, ny, nx = near.shape
        box = (slice(z0, z0 + nz), slice(y0, y0 + ny), slice(x0, x0 + nx))
        with torch.no_grad():
            observed = self.map.observed.to(field.device)
            mark = near & ~observed[box]
            field.sdf[0, 0][box][mark] = field.config.truncation
            observed[box] |= mark
            self.map.observed = observed
            if self.weights is not None:
                self.weights[box][mark] = 0.0
        return int(mark.sum())

    def follow(self, growth: Growth) -> None:
        """The weights move with the window (`window.WindowMove`); vertices that come back
        from the archive count as the prior did, those never observed 0."""
        if self.weights is None:
            return
        # A dense map grows only by moving its window (`SdfGridField.grower`).
        assert isinstance(growth, WindowMove), type(growth)
        self.weights = growth.carry(self.weights[None, None])[0, 0]
        self.weights[growth.entered & self.map.observed] = self.prior_weight
