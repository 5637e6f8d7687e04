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
"""

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from nerfcbf_drake.nerf import sparse_grad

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

    def validate(self):
        if self.voxel_size <= 0 or self.color_voxel_size <= 0:
            raise ValueError("voxel sizes must be positive")
        if not 0 < self.beta < self.truncation:
            raise ValueError("need 0 < beta < truncation")
        return self


def sdf_to_density(sdf, beta):
    """Point density (1/m) from signed distance (m): (1/beta) * sigmoid(-sdf/beta)."""
    return torch.sigmoid(-sdf / beta) / beta


class ColorDecoder(torch.nn.Module):
    """Tiny MLP: colour features -> RGB in [0, 1]."""

    def __init__(self, features, hidden):
        super().__init__()
        self.net = torch.nn.Sequential(
            torch.nn.Linear(features, hidden),
            torch.nn.ReLU(inplace=True),
            torch.nn.Linear(hidden, 3),
        )

    def forward(self, f):
        return torch.sigmoid(self.net(f))


def _grid_shape(extent, voxel):
    return tuple(int(math.ceil(e / voxel)) + 1 for e in extent)


def grid_layout(lo, hi, config):
    """(origin, (nx, ny, nz)): the (3,) float64 world position of vertex (0, 0, 0) and the
    vertex counts of the SDF grid that an `SdfGridField` over [lo, hi] with `config` holds
    (the bounds plus padding); a block grid of the same vertices uses it too."""
    lo = np.asarray(lo, np.float64) - config.padding
    hi = np.asarray(hi, np.float64) + config.padding
    return lo, _grid_shape(hi - lo, config.voxel_size)


class SdfGridField(torch.nn.Module):
    """Dense SDF grid + colour feature grid + colour decoder, on any torch device."""

    def __init__(self, lo, hi, config=None, device="cpu"):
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
        self.decoder = ColorDecoder(c.color_features, c.color_hidden)
        self.to(device)

    # -- geometry of the grid ------------------------------------------------------------
    @property
    def device(self):
        return self.sdf.device

    @property
    def grid_shape(self):
        """(nx, ny, nz) vertex counts of the SDF grid."""
        nz, ny, nx = self.sdf.shape[2:]
        return nx, ny, nz

    def extent_of(self, grid, voxel_size):
        """(3,) metric extent (x, y, z) of a (1, C, nz, ny, nx) grid with this spacing."""
        nz, ny, nx = grid.shape[2:]
        return torch.tensor(
            [(nx - 1) * voxel_size, (ny - 1) * voxel_size, (nz - 1) * voxel_size],
            dtype=torch.float32,
            device=grid.device,
        )

    def bounds(self):
        """(lo, hi) of the SDF grid in meters, numpy float64."""
        lo = self.origin.detach().cpu().numpy().astype(np.float64)
        return lo, lo + self.extent_of(self.sdf, self.config.voxel_size).cpu().numpy()

    def vertex_points(self):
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

    def sdf_at_vertices(self, index):
        """SDF values (M,) at flat vertex indices (M,) of the (nz, ny, nx) grid; within
        `sparse_grad.collecting`, the gradient is recorded sparsely."""
        sink = sparse_grad.active_sink()
        if sink is not None and torch.is_grad_enabled() and self.sdf.requires_grad:
            return sparse_grad.gather(self.sdf, index, sink)[:, 0]
        return self.sdf.reshape(-1)[index]

    # -- queries -----------------------------------------------------------------------
    def query_sdf(self, points):
        """Signed distance (m) at (..., 3) world points -> (...)."""
        return self.query_sdf_from(self.sdf, points)

    def query_sdf_from(self, sdf_grid, points, origin=None):
        """Signed distance from a snapshot `sdf_grid` shaped like `self.sdf` (renderer caches),
        its vertex (0, 0, 0) at `origin` (default the field's)."""
        return self._sample(
            sdf_grid, self.config.voxel_size, points, self.config.truncation, origin
        )[..., 0]

    def query_grid(self, grid, points, pad_value, origin=None):
        """Trilinear lookup of a (1, 1, nz, ny, nx) grid on the SDF's vertices (e.g. the
        observed grid as floats) at (..., 3) world points -> (...); outside reads
        `pad_value`; `origin` as in `query_sdf_from`."""
        return self._sample(grid, self.config.voxel_size, points, pad_value, origin)[..., 0]

    def query_density(self, points):
        """Density sigma (1/m) at (..., 3) world points -> (...)."""
        return sdf_to_density(self.query_sdf(points), self.config.beta)

    def query_color(self, points):
        """RGB in [0, 1] at (..., 3) world points -> (..., 3)."""
        features = self._sample(self.color_grid, self.config.color_voxel_size, points, 0.0)
        return self.decoder(features)

    def clamp_(self):
        """Keeps the SDF inside the truncation band (call after optimiser steps)."""
        with torch.no_grad():
            t = self.config.truncation
            self.sdf.clamp_(-t, t)
