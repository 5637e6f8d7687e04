"""Baselines the paper compares against: NeRF-Navigation adapted to teleop, and a density CBF.

Both are `safety_filter.SafetyController`s, with `VisualCbfFilter`'s ports (inputs `depth_image`,
`nominal_command`, `state_estimate`; outputs `command`, `diagnostics` named by
`safety_filter.DIAGNOSTIC_NAMES`), updating at the filter phase of the control tick, so the
diagram, the step logger and the viewer work unchanged.

Density. Both baselines read a point-wise density sigma(x) (1/m) through one interface, a
`DensityField`: `density(points)` with points (..., 3) as numpy or torch (torch results keep the
autograd graph). Implementations:
  * `GridDensity`: a dense SDF grid read trilinearly and turned into density with the learned
    map's own conversion, sigma = (1 / beta) * sigmoid(-sdf / beta) (`nerf.field.sdf_to_density`,
    same beta; a test checks the two agree), so learned and true densities share one scale;
    `ground_truth_density(scene)` fills one from the true mesh (exact distances with
    `MeshDistance`), the reference every learned density is compared to;
  * `FieldDensity`: wraps the learned map's `query_density`.

Density CBF (the paper's ablation, Section V-C): h(x) = d_c + sigma(x_hat), sigma at the robot's
estimated position, safe when h(x_t+1) <= alpha * h(x_t), with exactly `VisualCbf`'s bounded
candidate search (nominal first, line search towards braking, Gaussian batches, least-unsafe
fallback flagged infeasible). Only the barrier differs; d_c is in 1/m here, not meters.

NeRF-Navigation (Adamkiewicz et al. 2022, DESIGN.md section 7), adapted to teleop as the paper
did: every control step it optimises the commands of a short horizon of the plant's own
dynamics for
    J = w_track * sum_k ||u_k - u0||^2 + w_effort * sum_k ||u_k||^2
        + w_collision * sum_k mean_j sigma(p_k+1 + R(yaw_k+1) b_j)^2 * ||v_k||,
(u0 the human's command, held over the horizon: "stay close to the human's intended motion"),
b_j points filling the robot body, w_collision = 1e6 as published, with Adam through torch
autograd of the density. The first plan starts from an A* path on an occupancy grid of the
thresholded density towards where the nominal command would take the robot over the horizon;
later plans warm-start from the previous plan shifted by one step (receding horizon). The first
command of each plan is applied. There is no safety fallback: the method has none.
"""

import heapq
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from nerfcbf_drake.cbf import VisualCbf, min_depth
from nerfcbf_drake.safety_filter import SafetyController, VisualCbfFilter
from nerfcbf_drake.timing import CONTROL_PERIOD_S, FILTER_OFFSET_S



def _map_density_defaults():
    """(beta, truncation) of a built map's field (`nerf.build.build_field_config`, what
    `build_room1_map` and the shipped map use), so that ground truth and the map share one
    density scale; the values this module was written against otherwise."""
    try:
        from nerfcbf_drake.nerf.build import build_field_config

        config = build_field_config()
        return float(config.beta), float(config.truncation)
    except (ImportError, AttributeError):
        return 0.012, 0.16


# Density model shared by the ground truth and the learned map (a built map's field).
DENSITY_BETA, DENSITY_TRUNCATION = _map_density_defaults()  # meters, meters.
GT_VOXEL = 0.02  # meters; spacing of the ground-truth SDF grid.
GT_SLAB_HALF_HEIGHT = 0.04  # meters; the ground-truth grid covers z0 +- this (planar robots).


# ============================================================================================
# Density fields.


def sdf_to_density(sdf, beta=DENSITY_BETA):
    """Point density (1/m) from signed distance (m), numpy or torch: (1/beta) sigmoid(-sdf/beta).

    The learned map's conversion (`nerf.field.sdf_to_density`): 0.5 / beta on the surface,
    1 / beta deep inside, (1 / beta) exp(-d / beta) at a distance d >> beta outside.
    """
    if isinstance(sdf, torch.Tensor):
        return torch.sigmoid(-sdf / beta) / beta
    sdf = np.asarray(sdf, dtype=np.float64)
    return 0.5 * (1.0 + np.tanh(-0.5 * sdf / beta)) / beta  # sigmoid, overflow-free.


def density_at_distance(distance, beta=DENSITY_BETA):
    """The density at `distance` meters from a surface (free side), a float."""
    return float(sdf_to_density(np.array([distance]), beta)[0])


def distance_at_density(sigma, beta=DENSITY_BETA):
    """Inverse of `density_at_distance`: the distance (m) where the density is sigma (1/m)."""
    x = beta * sigma
    return float(beta * math.log((1.0 - x) / x))


class DensityField:
    """Interface: `density(points)` -> sigma (1/m) with points (..., 3) in meters, world frame.

    Numpy in gives numpy out; torch in gives torch out with gradients where the field allows.
    """

    beta = DENSITY_BETA

    def density(self, points):
        raise NotImplementedError

    def __call__(self, points):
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

    def __init__(self, sdf, origin, voxel, beta=DENSITY_BETA, truncation=DENSITY_TRUNCATION):
        sdf = np.asarray(sdf, dtype=np.float32)
        if sdf.ndim != 3 or min(sdf.shape) < 2:
            raise ValueError(f"sdf grid must be (nz, ny, nx) with every size >= 2, got "
                             f"{sdf.shape}")
        self.sdf_grid = torch.from_numpy(np.ascontiguousarray(sdf))[None, None]
        self.origin = torch.as_tensor(np.asarray(origin, np.float32))
        self.voxel = float(voxel)
        self.beta = float(beta)
        self.truncation = float(truncation)
        nz, ny, nx = sdf.shape
        self.extent = torch.tensor([(nx - 1) * voxel, (ny - 1) * voxel, (nz - 1) * voxel],
                                   dtype=torch.float32)

    @property
    def bounds(self):
        lo = self.origin.numpy().astype(np.float64)
        return lo, lo + self.extent.numpy()

    def sdf(self, points):
        """Signed distance (m) at (..., 3) points, numpy or torch."""
        as_numpy = not isinstance(points, torch.Tensor)
        p = torch.as_tensor(np.asarray(points, np.float32)) if as_numpy else points.float()
        shape = p.shape[:-1]
        g = (p.reshape(1, 1, 1, -1, 3) - self.origin) / self.extent * 2.0 - 1.0
        out = F.grid_sample(self.sdf_grid, g, mode="bilinear", padding_mode="border",
                            align_corners=True).reshape(-1)
        inside = (g.reshape(-1, 3).abs() <= 1.0).all(dim=-1)
        out = torch.where(inside, out, torch.full_like(out, self.truncation)).reshape(shape)
        return out.detach().numpy().astype(np.float64) if as_numpy else out

    def density(self, points):
        return sdf_to_density(self.sdf(points), self.beta)

    @classmethod
    def from_function(cls, sdf_fn, lo, hi, voxel, beta=DENSITY_BETA,
                      truncation=DENSITY_TRUNCATION):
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

    def __init__(self, field_obj, lock=None):
        self.field = field_obj
        self.lock = lock
        config = getattr(field_obj, "config", None)
        self.beta = float(getattr(config, "beta", DENSITY_BETA))
        self._frozen = None

    def freeze(self):
        if not hasattr(self.field, "query_sdf_from"):
            return
        if self.lock is not None:
            with self.lock:
                self._frozen = self.field.sdf.detach().clone()
        else:
            self._frozen = self.field.sdf.detach().clone()

    def density(self, points):
        if isinstance(points, torch.Tensor):
            points = points.to(self.field.device)
            if hasattr(self.field, "query_sdf_from"):
                grid = self._frozen if self._frozen is not None else (
                    self.field.sdf.detach().clone())
                return sdf_to_density(self.field.query_sdf_from(grid, points), self.beta)
            return self.field.query_density(points)
        p = torch.as_tensor(np.asarray(points, np.float32), device=self.field.device)
        with torch.no_grad():
            return self.field.query_density(p).cpu().numpy().astype(np.float64)


def _unsigned_distance_grid(distance, lo, n, voxel, truncation, coarse_factor=4):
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


def ground_truth_density(scene, z_center, half_height=GT_SLAB_HALF_HEIGHT, voxel=GT_VOXEL,
                         beta=DENSITY_BETA, truncation=DENSITY_TRUNCATION, cache_dir=None):
    """The true scene's density on a slab z_center +- half_height around a planar robot.

    The SDF is the exact *unsigned* distance to the mesh (a triangle soup has no inside). In free
    space, where the robot's body points are until it collides, this equals the signed
    distance; inside furniture it reads as free again, like a map that never saw the interior.

    Args:
        scene: a `scene.Scene`.
        z_center: height (m) of the robot's plane.
        cache_dir: if given, the grid is cached there (keyed by the mesh and the parameters).
    """
    from nerfcbf_drake.mesh_distance import MeshDistance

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
            return GridDensity(data["sdf"], data["origin"], float(data["voxel"]), beta,
                               truncation)
    distance = MeshDistance(scene.vertices, scene.triangles).distance
    sdf = _unsigned_distance_grid(distance, lo, n, voxel, truncation)
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(cache, sdf=sdf.astype(np.float32), origin=lo, voxel=voxel)
    return GridDensity(sdf, lo, voxel, beta, truncation)


def density_for(predictor, scene, z_center, cache_dir=None):
    """The density a baseline uses with `predictor`: the map's own, or ground truth.

    A learned-map predictor brings its map's density: `predictor.map.field` (the NeRF map's
    `SdfGridField`, differentiable) or a `predictor.field` with `query_density`. Ground-truth
    foresight pairs with the true scene's density (`ground_truth_density`). Any other
    predictor without a density is an error, never silently replaced by ground truth.
    """
    from nerfcbf_drake.predictors import GroundTruthPredictor

    nerf_map = getattr(predictor, "map", None)
    for owner in (nerf_map, predictor):
        field_obj = getattr(owner, "field", None)
        if field_obj is not None and hasattr(field_obj, "query_density"):
            return FieldDensity(field_obj, lock=getattr(owner, "lock", None))
    if isinstance(predictor, GroundTruthPredictor):
        return ground_truth_density(scene, z_center, cache_dir=cache_dir)
    raise ValueError(f"{type(predictor).__name__} exposes no density (need `map.field` or "
                     "`field` with `query_density`)")


def density_slice(density, lo_xy, hi_xy, z, resolution):
    """Density on a horizontal slice: returns (xs, ys, sigma (len(ys), len(xs)))."""
    xs = np.arange(lo_xy[0], hi_xy[0] + 1e-9, resolution)
    ys = np.arange(lo_xy[1], hi_xy[1] + 1e-9, resolution)
    yy, xx = np.meshgrid(ys, xs, indexing="ij")
    pts = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, z)], axis=1)
    return xs, ys, np.asarray(density(pts)).reshape(len(ys), len(xs))


def mesh_density_slice(scene, lo_xy, hi_xy, z, resolution, beta=DENSITY_BETA,
                       truncation=DENSITY_TRUNCATION):
    """Ground-truth density on a horizontal slice straight from exact mesh distances."""
    from nerfcbf_drake.mesh_distance import MeshDistance

    xs = np.arange(lo_xy[0], hi_xy[0] + 1e-9, resolution)
    ys = np.arange(lo_xy[1], hi_xy[1] + 1e-9, resolution)
    lo = np.array([xs[0], ys[0], z])
    sdf = _unsigned_distance_grid(MeshDistance(scene.vertices, scene.triangles).distance, lo,
                                  [len(xs), len(ys), 2], resolution, truncation)[0]
    return xs, ys, sdf_to_density(sdf, beta)


# ============================================================================================
# Density CBF (ablation).


class DensityCbf(VisualCbf):
    """h(x) = d_c + sigma(x_hat) with `VisualCbf`'s candidate search (safe when h <= 0).

    The current image is still read for its minimum depth (a diagnostic only); the barrier and
    the safety condition use the density at the robot's position alone, as in the paper.
    """

    def __init__(self, model, density, config=None, camera_config=None, dt=CONTROL_PERIOD_S):
        from nerfcbf_drake.camera import cbf_camera_config

        class _Camera:  # VisualCbf only reads the predictor's camera config.
            pass

        holder = _Camera()
        holder.camera_config = camera_config or cbf_camera_config()
        super().__init__(model, holder, config, dt)
        self.density = density
        self._beta = 0.0

    def barrier_of_states(self, states):
        """h for states (N, S)."""
        positions = np.atleast_2d(states)[:, :3]
        return self.config.d_c + np.asarray(self.density(positions), dtype=np.float64)

    def barrier_of_images(self, depth, states):
        mins = min_depth(depth, self._depth_max, self.config.max_invalid_fraction)
        return self.barrier_of_states(states), mins

    def predict_barrier(self, state, commands, depth_now=None):
        return self.barrier_of_states(self.model.step(state, commands, self.dt))


class DensityCbfFilter(VisualCbfFilter):
    """`DensityCbf` as a LeafSystem with `VisualCbfFilter`'s ports, state and timing."""

    def __init__(self, model, predictor, density, config=None, period=CONTROL_PERIOD_S,
                 offset=FILTER_OFFSET_S):
        super().__init__(model, predictor, config, period, offset)
        self.set_name("density_cbf_filter")
        self.cbf = DensityCbf(model, density, self.cbf.config, predictor.camera_config, period)


# ============================================================================================
# NeRF-Navigation.

PUBLISHED_FIRST_ITERATIONS = 2500  # Adam iterations of NeRF-Navigation's first plan.
PUBLISHED_REPLAN_ITERATIONS = 250  # per MPC replan.


@dataclass
class NerfNavConfig:
    """NeRF-Navigation's settings (published values noted where ours differ)."""

    horizon_s: float = 2.0  # seconds; ~2 s as published, at the control period's spacing.
    first_iterations: int = 250  # Adam iterations of the first plan (published: 2500).
    replan_iterations: int = 25  # Adam iterations per receding-horizon replan (published: 250).
    learning_rate: float = 1e-2  # Adam step (published range 1e-3..1e-2).
    w_collision: float = 1e6  # weight of mean sigma^2 * speed over body points (published).
    w_track: float = 1.0  # weight of ||u - u0||^2: stay close to the human's command.
    w_effort: float = 0.1  # weight of ||u||^2: control effort.
    w_speed_limit: float = 100.0  # penalty on planned speed above the plant's limit (DI).
    # Robot body points: the published 10 x 10 x 5 grid in a 0.1 x 0.1 x 0.04 m box; its
    # 0.1 m sides span our body sphere's diameter.
    body_points: tuple = (10, 10, 5)
    body_box: tuple = (0.1, 0.1, 0.04)  # meters.
    # A* initialisation.
    astar_cell: float = 0.05  # meters.
    # Threads torch may use while optimising. The tensors are small (~10k points), so thread
    # hand-off dominates: measured 4.4 ms per iteration with 1 thread against 21 ms with 2 on
    # these 2 shared cores. Restored after each plan.
    torch_threads: int = 1
    occupancy_density: float = 1.0  # 1/m; occupied where sigma exceeds this (~4.6 cm from a
    # surface with the map's beta = 1 cm)...
    astar_inflate: float = 0.05  # meters; ...inflated by the body radius.
    seed: int = 0

    def validate(self):
        if self.horizon_s < CONTROL_PERIOD_S:
            raise ValueError(f"horizon must be at least one control period, got {self.horizon_s}")
        if self.first_iterations < 0 or self.replan_iterations < 0:
            raise ValueError("iteration counts must be non-negative")
        if not self.learning_rate > 0:
            raise ValueError("learning rate must be positive")
        return self


def body_points(config):
    """(P, 3) body-frame points filling the robot body box (x forward, y left, z up)."""
    nx, ny, nz = config.body_points
    sx, sy, sz = config.body_box
    axes = [np.linspace(-s / 2, s / 2, n) if n > 1 else np.zeros(1)
            for s, n in ((sx, nx), (sy, ny), (sz, nz))]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return grid


class OccupancyGrid:
    """A planar occupancy grid at height z from thresholded density, for A*.

    Cell (i, j) covers x in [lo_x + i c, lo_x + (i+1) c), y likewise; `occupied[j, i]`.
    """

    def __init__(self, density, lo_xy, hi_xy, z, cell, threshold, inflate):
        self.cell = float(cell)
        self.lo = np.asarray(lo_xy, dtype=np.float64)
        nx = int(np.ceil((hi_xy[0] - lo_xy[0]) / cell))
        ny = int(np.ceil((hi_xy[1] - lo_xy[1]) / cell))
        xs = self.lo[0] + (np.arange(nx) + 0.5) * cell
        ys = self.lo[1] + (np.arange(ny) + 0.5) * cell
        yy, xx = np.meshgrid(ys, xs, indexing="ij")
        pts = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, z)], axis=1)
        self.sigma = np.asarray(density(pts), dtype=np.float64).reshape(ny, nx)
        occupied = self.sigma > threshold
        r = int(np.ceil(inflate / cell))
        if r > 0:
            grown = occupied.copy()
            for dj in range(-r, r + 1):
                for di in range(-r, r + 1):
                    if di * di + dj * dj > r * r:
                        continue
                    src = occupied[max(-dj, 0):ny - max(dj, 0), max(-di, 0):nx - max(di, 0)]
                    grown[max(dj, 0):ny - max(-dj, 0), max(di, 0):nx - max(-di, 0)] |= src
            occupied = grown
        self.occupied = occupied

    @property
    def shape(self):
        return self.occupied.shape

    def cell_of(self, xy):
        i = int(np.floor((xy[0] - self.lo[0]) / self.cell))
        j = int(np.floor((xy[1] - self.lo[1]) / self.cell))
        ny, nx = self.shape
        return min(max(i, 0), nx - 1), min(max(j, 0), ny - 1)

    def centre(self, cell):
        return self.lo + (np.asarray(cell, dtype=np.float64) + 0.5) * self.cell

    def free(self, cell):
        return not self.occupied[cell[1], cell[0]]


_NEIGHBOURS = [(di, dj, math.hypot(di, dj)) for di in (-1, 0, 1) for dj in (-1, 0, 1)
               if (di, dj) != (0, 0)]


def astar(grid, start, goal):
    """8-connected A* over free cells of `grid` from cell `start` to cell `goal`.

    If `goal` is occupied or unreachable, plans to the reachable free cell nearest to it.
    Returns the list of cells (start first), or [start] when the start is boxed in.
    """
    ny, nx = grid.shape
    g_cost = {start: 0.0}
    parent = {start: None}
    gx, gy = goal
    heap = [(math.hypot(start[0] - gx, start[1] - gy), 0.0, start)]
    best = start
    best_h = math.hypot(start[0] - gx, start[1] - gy)
    closed = set()
    while heap:
        _, g, cell = heapq.heappop(heap)
        if cell in closed:
            continue
        closed.add(cell)
        h = math.hypot(cell[0] - gx, cell[1] - gy)
        if h < best_h:
            best, best_h = cell, h
        if cell == goal:
            break
        for di, dj, step in _NEIGHBOURS:
            nb = (cell[0] + di, cell[1] + dj)
            if not (0 <= nb[0] < nx and 0 <= nb[1] < ny) or not grid.free(nb):
                continue
            ng = g + step
            if ng < g_cost.get(nb, math.inf):
                g_cost[nb] = ng
                parent[nb] = cell
                heapq.heappush(heap, (ng + math.hypot(nb[0] - gx, nb[1] - gy), ng, nb))
    path, cell = [], best
    while cell is not None:
        path.append(cell)
        cell = parent[cell]
    return path[::-1]


def _rotate_t(yaw, v):
    c, s = torch.cos(yaw), torch.sin(yaw)
    return torch.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], dim=-1)


def rollout_torch(model_name, x0, U, dt):
    """Differentiable rollout of the planar models over a horizon.

    Same discretisation as `dynamics` except: the single integrator moves along the heading of
    the step's start (exact for zero yaw rate); speed saturation of the double integrator is
    left to a penalty. Returns positions (H, 3) of states 1..H, yaws (H,), and the world speed
    (H,) of each step.
    """
    x0 = torch.as_tensor(x0, dtype=torch.float32)
    H = U.shape[0]
    yaw_start = x0[3] + torch.cumsum(U[:, 2], dim=0) * dt - U[:, 2] * dt  # heading at step k.
    yaws = yaw_start + U[:, 2] * dt
    if model_name == "double":
        a_world = _rotate_t(yaw_start, U[:, :2])
        v_next = x0[4:6] + torch.cumsum(a_world * dt, dim=0)
        v_prev = torch.cat([x0[None, 4:6], v_next[:-1]], dim=0)
        step_xy = 0.5 * (v_prev + v_next) * dt
        speed = torch.linalg.norm(v_next, dim=-1)
    else:
        if model_name == "dubins":
            v_body = torch.stack([U[:, 0], torch.zeros_like(U[:, 0])], dim=-1)
            yaw_start = x0[3] + torch.cumsum(U[:, 1], dim=0) * dt - U[:, 1] * dt
            yaws = yaw_start + U[:, 1] * dt
        else:
            v_body = U[:, :2]
        v_world = _rotate_t(yaw_start, v_body)
        step_xy = v_world * dt
        speed = torch.linalg.norm(v_world + 1e-12, dim=-1)
    xy = x0[:2] + torch.cumsum(step_xy, dim=0)
    positions = torch.cat([xy, x0[2].expand(H, 1)], dim=1)
    return positions, yaws, speed


@dataclass
class PlanInfo:
    """What one NeRF-Navigation plan did."""

    iterations: int
    cost_history: list  # total cost before each Adam step, then the final cost.
    final_collision: float  # collision term of the returned plan.
    max_body_density: float  # largest body-point density along the returned plan (1/m).
    compute_ms: float
    astar_path: list = field(default_factory=list)  # world xy of the A* initialisation.


class NerfNavigationPlanner:
    """NeRF-Navigation's trajectory optimiser on a planar model, independent of Drake.

    Args:
        model: a `dynamics.PlanarModel`.
        density: a `DensityField` (torch queries must be differentiable).
        config: `NerfNavConfig`.
        bounds_xy: ((x_lo, y_lo), (x_hi, y_hi)) of the occupancy grid for A*.
        dt: spacing of the plan's states (the control period).
    """

    def __init__(self, model, density, config=None, bounds_xy=None, dt=CONTROL_PERIOD_S):
        self.model = model
        self.density = density
        self.config = (config or NerfNavConfig()).validate()
        self.dt = dt
        self.horizon = max(1, int(round(self.config.horizon_s / dt)))
        self.bounds_xy = bounds_xy
        self._body = torch.as_tensor(body_points(self.config), dtype=torch.float32)
        self._plan = None  # (H, C) warm start.
        self.grid = None
        self.history = []  # PlanInfo per step.

    def reset(self):
        self._plan = None
        self.history = []

    # -- pieces --------------------------------------------------------------------------
    def nominal_rollout(self, state, u0):
        states, out = np.asarray(state, float)[None], []
        for _ in range(self.horizon):
            states = self.model.step(states, u0[None], self.dt)
            out.append(states[0])
        return np.array(out)

    def occupancy(self, z):
        if self.grid is None:
            if self.bounds_xy is None:
                raise ValueError("A* needs bounds_xy for its occupancy grid")
            c = self.config
            self.grid = OccupancyGrid(self.density, self.bounds_xy[0], self.bounds_xy[1], z,
                                      c.astar_cell, c.occupancy_density, c.astar_inflate)
        return self.grid

    def astar_initialisation(self, state, u0):
        """Commands (H, C) following an A* path towards the nominal horizon's end point."""
        state = np.asarray(state, float)
        nominal = self.nominal_rollout(state, u0)
        grid = self.occupancy(state[2])
        path_cells = astar(grid, grid.cell_of(state[:2]), grid.cell_of(nominal[-1, :2]))
        path = [state[:2]] + [grid.centre(c) for c in path_cells[1:]]
        if len(path_cells) > 1 and grid.cell_of(nominal[-1, :2]) == path_cells[-1]:
            path[-1] = nominal[-1, :2]
        path = np.array(path)
        # Walk the path at the nominal's pace (its per-step advance), stopping at its end.
        advance = np.linalg.norm(np.diff(np.vstack([state[:2], nominal[:, :2]]), axis=0), axis=1)
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(seg)])
        targets = np.minimum(np.cumsum(advance), arc[-1])
        waypoints = np.stack([np.interp(targets, arc, path[:, 0]),
                              np.interp(targets, arc, path[:, 1])], axis=1)
        U = self._commands_through(state, waypoints, u0)
        return U, path

    def _commands_through(self, state, waypoints, u0):
        """Commands whose rollout passes (approximately) through planar waypoints (H, 2)."""
        m = self.model
        U = np.tile(np.asarray(u0, float), (self.horizon, 1))
        prev = np.vstack([state[:2], waypoints[:-1]])
        v_world = (waypoints - prev) / self.dt
        yaw = state[3]
        if m.name == "double":
            v_prev = np.vstack([state[4:6], v_world[:-1]])
            a_world = (v_world - v_prev) / self.dt
            vec = a_world
        else:
            vec = v_world
        c, s = np.cos(yaw), np.sin(yaw)
        body = np.stack([c * vec[:, 0] + s * vec[:, 1], -s * vec[:, 0] + c * vec[:, 1]], axis=1)
        if m.name == "dubins":
            U[:, 0] = body[:, 0]
        else:
            U[:, :2] = body
        return m.clip_command(U)

    def cost_terms(self, state, U, u0):
        """(total, collision, max body density) for commands U (H, C) (torch)."""
        c = self.config
        positions, yaws, speed = rollout_torch(self.model.name, state, U, self.dt)
        cy, sy = torch.cos(yaws), torch.sin(yaws)
        b = self._body
        offsets = torch.stack([cy[:, None] * b[None, :, 0] - sy[:, None] * b[None, :, 1],
                               sy[:, None] * b[None, :, 0] + cy[:, None] * b[None, :, 1],
                               b[None, :, 2].expand(len(yaws), -1)], dim=-1)
        pts = positions[:, None, :] + offsets  # (H, P, 3)
        sigma = self.density(pts.reshape(-1, 3)).reshape(pts.shape[:2]).float()
        collision = c.w_collision * ((sigma ** 2).mean(dim=1) * speed).sum()
        u0_t = torch.as_tensor(u0, dtype=torch.float32)
        track = c.w_track * ((U - u0_t) ** 2).sum()
        effort = c.w_effort * (U ** 2).sum()
        total = collision + track + effort
        if self.model.name == "double":
            over = torch.relu(speed - self.model.limits.max_speed)
            total = total + c.w_speed_limit * (over ** 2).sum()
        return total, collision, sigma.max()

    def _project(self, U):
        with torch.no_grad():
            U.copy_(torch.as_tensor(self.model.clip_command(U.detach().numpy()),
                                    dtype=torch.float32))

    def optimise(self, state, u0, U_init, iterations):
        previous = torch.get_num_threads()
        if self.config.torch_threads > 0:
            torch.set_num_threads(self.config.torch_threads)
        try:
            return self._optimise(state, u0, U_init, iterations)
        finally:
            torch.set_num_threads(previous)

    def _optimise(self, state, u0, U_init, iterations):
        """Adam (Kingma & Ba; torch.optim.Adam's defaults) with projection onto the limits.

        Written out rather than torch.optim.Adam, whose first construction imports torch's
        compiler stack (~2-5 s here), which would be charged to the first plan.
        """
        lr, b1, b2, eps = self.config.learning_rate, 0.9, 0.999, 1e-8
        U = torch.tensor(np.asarray(U_init, np.float32), requires_grad=True)
        m = torch.zeros_like(U)
        v = torch.zeros_like(U)
        history = []
        for k in range(1, iterations + 1):
            total, _, _ = self.cost_terms(state, U, u0)
            history.append(float(total.detach()))
            (grad,) = torch.autograd.grad(total, U)
            with torch.no_grad():
                m.mul_(b1).add_(grad, alpha=1.0 - b1)
                v.mul_(b2).addcmul_(grad, grad, value=1.0 - b2)
                step = lr * (m / (1.0 - b1 ** k)) / ((v / (1.0 - b2 ** k)).sqrt() + eps)
                U.sub_(step)
            self._project(U)
        with torch.no_grad():
            total, collision, sigma_max = self.cost_terms(state, U, u0)
        history.append(float(total))
        return U.detach().numpy().astype(np.float64), history, float(collision), float(sigma_max)

    # -- one control step -----------------------------------------------------------------
    def plan(self, state, u0):
        """Plans from `state` for nominal `u0`; returns (first command, PlanInfo)."""
        start = time.perf_counter()
        state = np.asarray(state, dtype=np.float64).reshape(-1)
        u0 = self.model.clip_command(np.asarray(u0, dtype=np.float64).reshape(-1))[0]
        path = []
        freeze = getattr(self.density, "freeze", None)
        if freeze is not None:
            freeze()  # One consistent snapshot of a map that is being updated online.
        if self._plan is None:
            U_init, path = self.astar_initialisation(state, u0)
            iterations = self.config.first_iterations
        else:
            U_init = np.vstack([self._plan[1:], self._plan[-1:]])
            iterations = self.config.replan_iterations
        U, history, collision, sigma_max = self.optimise(state, u0, U_init, iterations)
        if not np.all(np.isfinite(U)):
            U = np.tile(self.model.brake_command(state, self.dt), (self.horizon, 1))
        self._plan = U
        info = PlanInfo(iterations=iterations, cost_history=history, final_collision=collision,
                        max_body_density=sigma_max,
                        compute_ms=1e3 * (time.perf_counter() - start),
                        astar_path=[list(map(float, p)) for p in path])
        self.history.append(info)
        return self.model.clip_command(U[0])[0], info


class NerfNavigationController(SafetyController):
    """NeRF-Navigation as a LeafSystem with `VisualCbfFilter`'s ports and timing.

    The warm-start plan lives in the planner (a member, not Drake state, as heavy map state
    does in this project); it resets at the first tick. Diagnostics: `h` is the visual barrier
    of the current image (d_c - min depth [+ beta ||v||]), for comparison only, never used by
    the planner; `h_next` is NaN; `candidates` holds the Adam iterations of the step;
    `infeasible` is 1 when the returned plan still puts a body point above the occupancy
    density (the planner itself believes the plan collides).
    """

    def __init__(self, model, planner, camera_config, cbf_config, period=CONTROL_PERIOD_S,
                 offset=FILTER_OFFSET_S):
        super().__init__(model, "nerf_navigation", period, offset)
        self.planner = planner
        self._camera = camera_config
        self._cbf = cbf_config

    def decide(self, depth, u0, state, step_index):
        if step_index == 0:
            self.planner.reset()
        start = time.perf_counter()
        observed = float(min_depth(depth, self._camera.depth_max)[0])
        speed = float(np.linalg.norm(self.model.velocity_world(state[None])[0]))
        beta = self._cbf.beta if self.model.name == "double" else 0.0
        h = self._cbf.d_c - observed + beta * speed
        if np.all(np.isfinite(u0)):
            command, info = self.planner.plan(state, u0)
            iterations, flagged = info.iterations, (
                info.max_body_density > self.planner.config.occupancy_density)
        else:
            command, iterations, flagged = self.model.brake_command(state, self.period), 0, True
            u0 = np.zeros_like(u0)
        u0_exec = self.model.clip_command(u0)[0]
        intervention = float(np.linalg.norm(command - u0_exec))
        return command, np.array([
            h, np.nan, intervention, float(intervention > 1e-9), float(flagged), iterations,
            1e3 * (time.perf_counter() - start), observed])


# ============================================================================================
# Factory (used by diagram.make_controller).


def scene_bounds_xy(scene):
    lo, hi = scene.bounds
    return (float(lo[0]) - 0.1, float(lo[1]) - 0.1), (float(hi[0]) + 0.1, float(hi[1]) + 0.1)


def make_baseline_controller(config, model, predictor, scene, density=None):
    """The baseline named `config.controller` ("density-cbf" or "nerf-navigation").

    `config` is a `TeleopConfig` (its `cbf` holds d_c, alpha and the search budget; for the
    density CBF d_c is in 1/m); NeRF-Navigation's settings come from `config.nerf_nav` when the
    config carries one (e.g. `experiments.ExperimentConfig`), else `NerfNavConfig()`.
    """
    import dataclasses

    from nerfcbf_drake.scene import default_start_pose

    cbf_config = dataclasses.replace(config.cbf, seed=config.seed)
    z = float(config.start[2]) if config.start else float(default_start_pose(scene)[2])
    if density is None:
        density = density_for(predictor, scene, z,
                              cache_dir=getattr(config, "cache_dir", None) or None)
    if config.controller == "density-cbf":
        return DensityCbfFilter(model, predictor, density, cbf_config)
    if config.controller == "nerf-navigation":
        nav = dataclasses.replace(getattr(config, "nerf_nav", None) or NerfNavConfig(),
                                  seed=config.seed)
        planner = NerfNavigationPlanner(model, density, nav, scene_bounds_xy(scene))
        return NerfNavigationController(model, planner, predictor.camera_config, cbf_config)
    raise ValueError(f"not a baseline controller: '{config.controller}'")
