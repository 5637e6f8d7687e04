"""Accuracy of a map against ground truth: Drake's true depth at held-out camera poses and
along the paper's worst-case runs (their poses: `episode.worst_case_trajectories`).

Metrics (all over pixels where the true depth is valid, i.e. finite and > 0):
- depth L1 (m): mean |predicted - true|; a predicted "nothing" (+inf) counts as depth_max, so
  holes in the map are paid for, not hidden;
- hole fraction: valid true pixels the map renders as +inf;
- min-depth error (m): per view |min predicted - min true|, the quantity the CBF uses; its
  signed form (predicted - true) is positive where the map puts the nearest obstacle farther
  than it is, the unsafe direction.
"""

from typing import TYPE_CHECKING, Optional, Sequence

import numpy as np
import numpy.typing as npt

from nerfcbf_drake.nerf.scan import ScanConfig, plan_viewpoints, point_triangle_distance
from nerfcbf_drake.sensing.camera import PinholeCameraConfig, planar_poses_to_X_WC

if TYPE_CHECKING:  # Annotations only: scenes load Drake.
    from nerfcbf_drake.scenes.scene import Scene


def heldout_poses(
    scene: "Scene",
    n: int,
    seed: int = 12345,
    config: Optional[ScanConfig] = None,
    heights: Sequence[float] = (),
    min_clearance: float = 0.2,
) -> np.ndarray:
    """Up to n level robot-camera poses at random free-space points and yaws, off the scan grid.

    Half of them (when `heights` is given) sit at the robot's height(s), where the filter
    renders; the rest anywhere in the free space.
    """
    rng = np.random.default_rng(seed)
    config = config or ScanConfig()
    points = plan_viewpoints(scene, config, heights)
    lo, hi = scene.bounds
    pick = points[rng.integers(0, len(points), n)]
    # Offsets of up to a third of the grid spacing keep the views off the training positions.
    offsets = rng.uniform(-1, 1, (n, 3)) * config.spacing / 3
    pos = np.clip(pick + offsets, lo + 0.2, hi - 0.2)
    if len(heights):
        robot = rng.uniform(size=n) < 0.5
        pos[robot, 2] = rng.choice(np.asarray(heights, np.float64), robot.sum())
    # The offsets may bring a view close to furniture: keep the robot's clearance.
    clear = point_triangle_distance(pos, scene.vertices, scene.triangles) >= min_clearance
    pos, yaw = pos[clear], rng.uniform(-np.pi, np.pi, n)[clear]
    return planar_poses_to_X_WC(np.c_[pos, yaw])


def depth_metrics(
    pred: npt.ArrayLike, true: npt.ArrayLike, camera_config: PinholeCameraConfig
) -> dict:
    """Accuracy of predicted depth images against true ones.

    Args:
        pred, true: (N, h, w) z-depth with the sensor conventions.
        camera_config: for depth_max.

    Returns:
        dict of floats: depth_l1, depth_l1_median, depth_abs_p95, hole_fraction,
        min_depth_err_p95, min_depth_err_max, n_views.
    """
    pred = np.asarray(pred, np.float64)
    true = np.asarray(true, np.float64)
    valid = np.isfinite(true) & (true > 0)
    filled = np.where(np.isfinite(pred), pred, camera_config.depth_max)
    err = np.abs(filled - true)[valid]
    holes = (~np.isfinite(pred) & valid).sum() / max(valid.sum(), 1)
    min_err = np.abs(min_depth_errors(pred, true, camera_config))
    min_err = min_err if min_err.size else np.zeros(1)
    return {
        "depth_l1": float(err.mean()) if err.size else float("nan"),
        "depth_l1_median": float(np.median(err)) if err.size else float("nan"),
        "depth_abs_p95": float(np.percentile(err, 95)) if err.size else float("nan"),
        "hole_fraction": float(holes),
        "min_depth_err_p95": float(np.percentile(min_err, 95)),
        "min_depth_err_max": float(min_err.max()),
        "n_views": int(len(pred)),
    }


def color_metrics(pred: npt.ArrayLike, true: npt.ArrayLike, true_depth: np.ndarray) -> dict:
    """Accuracy of predicted colour images (`NerfMap.render_color`) against true ones.

    Args:
        pred: (N, h, w, 3) RGB in [0, 1].
        true: (N, h, w, 3) uint8 RGB.
        true_depth: (N, h, w) true z-depth: only pixels that see a surface count.

    Returns:
        dict of floats: color_l1 (mean |pred - true| per channel, in [0, 1]), color_psnr_db,
        and color_l1_grey, the same L1 of a constant mid-grey image (what a map that learned
        no colour scores).
    """
    pred = np.asarray(pred, np.float64)
    true = np.asarray(true, np.float64) / 255.0
    valid = np.isfinite(true_depth) & (true_depth > 0)
    if not valid.any():
        return {
            "color_l1": float("nan"),
            "color_psnr_db": float("nan"),
            "color_l1_grey": float("nan"),
        }
    err = pred[valid] - true[valid]
    mse = float((err**2).mean())
    return {
        "color_l1": float(np.abs(err).mean()),
        "color_psnr_db": float(10 * np.log10(1.0 / max(mse, 1e-12))),
        "color_l1_grey": float(np.abs(0.5 - true[valid]).mean()),
    }


def min_depth_errors(
    pred: npt.ArrayLike, true: npt.ArrayLike, camera_config: PinholeCameraConfig
) -> np.ndarray:
    """Signed per-view min-depth error (m): min predicted - min true depth.

    Views without a valid true pixel are left out. The predicted minimum is over all pixels
    (+inf or NaN read as depth_max), as the CBF takes it; the true one over valid pixels.
    Positive: the map thinks the nearest obstacle is farther than it is (unsafe).

    Returns:
        (M,) float64, M <= N.
    """
    pred = np.asarray(pred, np.float64)
    true = np.asarray(true, np.float64)
    valid = np.isfinite(true) & (true > 0)
    keep = valid.any(axis=(1, 2))
    p_min = np.where(np.isfinite(pred), pred, camera_config.depth_max).min(
        axis=(1, 2), initial=np.inf
    )
    t_min = np.where(valid, true, np.inf).min(axis=(1, 2), initial=np.inf)
    return (p_min - t_min)[keep]


def signed_min_depth_stats(
    pred: npt.ArrayLike, true: npt.ArrayLike, camera_config: PinholeCameraConfig
) -> dict:
    """Percentiles of the signed min-depth error (pred - true, m; positive = unsafe)."""
    err = min_depth_errors(pred, true, camera_config)
    if not err.size:
        return {}
    return {
        "signed_min_depth_err_min": float(err.min()),
        "signed_min_depth_err_p5": float(np.percentile(err, 5)),
        "signed_min_depth_err_median": float(np.median(err)),
        "signed_min_depth_err_p95": float(np.percentile(err, 95)),
        "signed_min_depth_err_max": float(err.max()),
    }


def tracking_trajectory(
    scene: "Scene",
    seconds: float = 60.0,
    rate_hz: float = 10.0,
    speed: float = 0.25,
    height: Optional[float] = None,
    seed: int = 0,
    config: Optional[ScanConfig] = None,
) -> np.ndarray:
    """A smooth planar (x, y, z, yaw) path through the free space, for tracking runs.

    Walks the free viewpoint grid at one height from neighbour to neighbour (adjacent grid
    points both have clearance, so the segment between them stays clear of the mesh),
    interpolates at `speed` m/s and sweeps the yaw around the direction of travel.

    Returns:
        (N, 4) planar poses, N = seconds * rate_hz.
    """
    config = config or ScanConfig()
    rng = np.random.default_rng(seed)
    points = plan_viewpoints(scene, config, () if height is None else [height])
    z = height if height is not None else np.median(points[:, 2])
    layer = points[np.abs(points[:, 2] - z) < 1e-6]
    step = config.spacing
    current = layer[rng.integers(len(layer))]
    walk, heading = [current], rng.uniform(-np.pi, np.pi)
    length_needed = seconds * speed + step
    while (len(walk) - 1) * step < length_needed:
        near = layer[np.abs(np.linalg.norm(layer - current, axis=1) - step) < 1e-6]
        if len(near) == 0:
            break
        dirs = np.arctan2(near[:, 1] - current[1], near[:, 0] - current[0])
        # Prefer going straight on: fewer U-turns, more of the room covered.
        score = np.cos(dirs - heading) + rng.uniform(0, 0.8, len(near))
        nxt = near[np.argmax(score)]
        heading = np.arctan2(nxt[1] - current[1], nxt[0] - current[0])
        walk.append(nxt)
        current = nxt
    path = np.asarray(walk)
    n = int(round(seconds * rate_hz))
    s = np.arange(n) * speed / rate_hz  # arc length at each tick.
    seg = np.minimum((s / step).astype(int), len(path) - 2)
    frac = np.clip(s / step - seg, 0.0, 1.0)[:, None]
    pos = path[seg] * (1 - frac) + path[seg + 1] * frac
    travel = np.arctan2(*(path[seg + 1] - path[seg])[:, [1, 0]].T)
    # Smooth the yaw: unwrap the direction of travel, low-pass it, add a slow sweep.
    travel = np.unwrap(travel)
    kernel = np.ones(15) / 15
    smooth = np.convolve(np.pad(travel, 7, mode="edge"), kernel, mode="valid")
    yaw = smooth + 0.6 * np.sin(2 * np.pi * np.arange(n) / (rate_hz * 12.0))
    return np.c_[pos, yaw]


def ate_rmse(estimates: npt.ArrayLike, truths: npt.ArrayLike) -> float:
    """Absolute trajectory error (RMSE of camera positions, m); poses share the world frame."""
    e = np.asarray(estimates)[:, :3, 3] - np.asarray(truths)[:, :3, 3]
    return float(np.sqrt((e**2).sum(axis=1).mean()))
