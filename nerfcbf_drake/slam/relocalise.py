"""Relocalisation: search a neighbourhood of poses for the one the map explains best.

Gauss-Newton tracking (`NerfSlamCore.track`) only converges inside its outlier band (±12 cm of
SDF): after a pose jump larger than that (a kidnap, wheel slip, a bump), the points that would
pull the estimate over fall outside the band, and the tracker settles on the motion model's
pose while the floor, ceiling and the walls parallel to the jump still fit. `relocalise`
escapes that local minimum:

  1. coarse: the frame's sampled points (those tracking used) are scored at every pose of a
     planar grid around the tracked pose (x, y offsets up to `radius`, every `step`; yaw
     offsets up to `yaw_radius`, every `yaw_step`; yaw turns about the camera centre) by
     their mean truncated |SDF| (min(|sdf|, band)): one batched trilinear lookup;
  2. fine: Gauss-Newton (the tracker's own, same band and degeneracy rule) from the `refine`
     best grid poses;
  3. the refined pose with the largest inlier fraction (then the smallest residual) wins.

The planar robot's camera is level at a fixed height, so the search spans x, y and yaw only.
Whether the result is adopted is the caller's decision (`NerfSlam`, by the tracking health
rules in `slam.health`).
"""

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Optional

import numpy as np
import numpy.typing as npt
import torch

if TYPE_CHECKING:  # Annotations only.
    from nerfcbf_drake.slam.core import NerfSlamCore


@dataclass
class RelocalisationConfig:
    """Search neighbourhood and effort of `relocalise` (see the module docstring)."""

    radius: float = 0.3  # m: x and y offsets up to this from the tracked pose...
    step: float = 0.1  # ...every this (inside the tracker's ±12 cm basin).
    yaw_radius: float = 0.3  # rad.
    yaw_step: float = 0.1  # rad.
    coarse_points: int = 200  # sampled points scored per grid pose.
    refine: int = 3  # best grid poses refined by Gauss-Newton.
    enabled: bool = True

    def validate(self) -> None:
        """Raises ValueError naming the key of a value out of range."""
        for name in ("radius", "step", "yaw_radius", "yaw_step"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"relocalisation {name} must be >= 0, got {value}")
        if self.step <= 0 or self.yaw_step <= 0:
            raise ValueError("relocalisation step and yaw_step must be > 0")
        if self.coarse_points < 1 or self.refine < 1:
            raise ValueError("relocalisation coarse_points and refine must be >= 1")


def _offsets(radius: float, step: float) -> np.ndarray:
    n = int(np.floor(radius / step + 1e-9))
    return step * np.arange(-n, n + 1)


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def candidate_poses(X_WC: npt.ArrayLike, config: RelocalisationConfig) -> np.ndarray:
    """(G, 4, 4) grid poses around X_WC: world x/y offsets, yaw about the camera centre."""
    X_WC = np.asarray(X_WC, np.float64)
    poses = []
    for dyaw in _offsets(config.yaw_radius, config.yaw_step):
        R = _rot_z(dyaw) @ X_WC[:3, :3]
        for dx in _offsets(config.radius, config.step):
            for dy in _offsets(config.radius, config.step):
                X = np.eye(4)
                X[:3, :3], X[:3, 3] = R, X_WC[:3, 3] + [dx, dy, 0.0]
                poses.append(X)
    return np.array(poses)


def coarse_costs(core: "NerfSlamCore", p_C: torch.Tensor, poses: np.ndarray) -> np.ndarray:
    """Mean truncated |sdf| (m) of the points `p_C` (N, 3) at each pose (G, 4, 4) -> (G,)."""
    snapshot = core.map.renderer
    R = torch.as_tensor(poses[:, :3, :3], dtype=torch.float64, device=p_C.device)
    t = torch.as_tensor(poses[:, :3, 3], dtype=torch.float64, device=p_C.device)
    with torch.no_grad():
        p_W = torch.einsum("gij,nj->gni", R, p_C) + t[:, None, :]
        s = snapshot.field_sdf_at(p_W.float()).abs()
        return s.clamp(max=core.tracking.band).mean(dim=1).double().cpu().numpy()


def relocalise(
    core: "NerfSlamCore",
    p_C: torch.Tensor,
    X_WC: npt.ArrayLike,
    config: Optional[RelocalisationConfig] = None,
) -> tuple[np.ndarray, dict[str, Any]]:
    """Searches around X_WC for the pose that best explains the points `p_C` (camera frame).

    Args:
        core: the `NerfSlamCore` (its map's committed snapshot and its tracker).
        p_C: (N, 3) float64 tensor of back-projected pixels (`core.last_points`).
        X_WC: (4, 4) the tracked pose, the centre of the search.
        config: a `RelocalisationConfig`.

    Returns:
        (X (4, 4), fit): the best refined pose and its fit (`NerfSlamCore.fit`'s dict).
    """
    config = config or RelocalisationConfig()
    poses = candidate_poses(X_WC, config)
    coarse = p_C
    if len(p_C) > config.coarse_points:  # An even subsample: the points are already random.
        coarse = p_C[torch.linspace(0, len(p_C) - 1, config.coarse_points).long()]
    costs = coarse_costs(core, coarse, poses)
    best: Optional[tuple[tuple[float, float], np.ndarray, dict[str, Any]]] = None
    for index in np.argsort(costs, kind="stable")[: config.refine]:
        X, fit = core.refine(p_C, poses[index])
        key = (fit["inlier_fraction"], -np.nan_to_num(fit["residual"], nan=np.inf))
        if best is None or key > best[0]:
            best = (key, X, fit)
    assert best is not None  # refine >= 1 and the grid holds X_WC itself.
    return best[1], best[2]
