"""Baselines the paper compares against: a density CBF and NeRF-Navigation adapted to teleop.

Both are `safety.filter.SafetyController`s, with `VisualCbfFilter`'s ports (inputs `depth_image`,
`nominal_command`, `state_estimate`; outputs `command`, `diagnostics` named by
`safety.filter.DIAGNOSTIC_NAMES`), updating at the filter phase of the control tick, so the
diagram, the step logger and the viewer work unchanged.

Modules:
  * `density`: the point density sigma(x) both read (learned map or ground truth, one scale);
  * `density_cbf`: the density CBF (the visual CBF's search over h = d_c + sigma(x));
  * `astar`: the occupancy grid and A* that initialise NeRF-Navigation;
  * `nerf_navigation`: NeRF-Navigation's trajectory optimiser and its LeafSystem.

`make_baseline_controller` builds the one a `TeleopConfig` names.
"""

import dataclasses

from nerfcbf_drake.baselines.astar import OccupancyGrid, astar
from nerfcbf_drake.baselines.density import (
    DENSITY_BETA,
    DENSITY_TRUNCATION,
    GT_SLAB_HALF_HEIGHT,
    GT_VOXEL,
    DensityField,
    FieldDensity,
    GridDensity,
    density_at_distance,
    density_for,
    density_slice,
    distance_at_density,
    ground_truth_density,
    mesh_density_slice,
    sdf_to_density,
)
from nerfcbf_drake.baselines.density_cbf import DensityBarrier, DensityCbfFilter, make_density_cbf
from nerfcbf_drake.baselines.nerf_navigation import (
    PUBLISHED_FIRST_ITERATIONS,
    PUBLISHED_REPLAN_ITERATIONS,
    NerfNavConfig,
    NerfNavigationController,
    NerfNavigationPlanner,
    PlanInfo,
    body_points,
    rollout_torch,
)

__all__ = [
    "DENSITY_BETA",
    "DENSITY_TRUNCATION",
    "GT_SLAB_HALF_HEIGHT",
    "GT_VOXEL",
    "DensityField",
    "FieldDensity",
    "GridDensity",
    "density_at_distance",
    "density_for",
    "density_slice",
    "distance_at_density",
    "ground_truth_density",
    "mesh_density_slice",
    "sdf_to_density",
    "DensityBarrier",
    "DensityCbfFilter",
    "make_density_cbf",
    "OccupancyGrid",
    "astar",
    "PUBLISHED_FIRST_ITERATIONS",
    "PUBLISHED_REPLAN_ITERATIONS",
    "NerfNavConfig",
    "NerfNavigationController",
    "NerfNavigationPlanner",
    "PlanInfo",
    "body_points",
    "rollout_torch",
    "scene_bounds_xy",
    "make_baseline_controller",
]


def scene_bounds_xy(scene):
    """((x_lo, y_lo), (x_hi, y_hi)) of `scene` plus 0.1 m: NeRF-Navigation's A* grid."""
    lo, hi = scene.bounds
    return (float(lo[0]) - 0.1, float(lo[1]) - 0.1), (float(hi[0]) + 0.1, float(hi[1]) + 0.1)


def make_baseline_controller(config, model, predictor, scene, density=None):
    """The baseline named `config.controller` ("density-cbf" or "nerf-navigation").

    `config` is a `TeleopConfig` (its `cbf` holds d_c, alpha and the search budget; for the
    density CBF d_c is in 1/m); NeRF-Navigation's settings come from `config.nerf_nav` when the
    config carries one (a campaign's `generator.BaselineRunConfig`), else `NerfNavConfig()`.
    """
    from nerfcbf_drake.scenes.scene import default_start_pose

    cbf_config = dataclasses.replace(config.cbf, seed=config.seed)
    z = float(config.start[2]) if config.start else float(default_start_pose(scene)[2])
    if density is None:
        density = density_for(
            predictor, scene, z, cache_dir=getattr(config, "cache_dir", None) or None
        )
    if config.controller == "density-cbf":
        return DensityCbfFilter(model, predictor, density, cbf_config)
    if config.controller == "nerf-navigation":
        nav = dataclasses.replace(
            getattr(config, "nerf_nav", None) or NerfNavConfig(), seed=config.seed
        )
        planner = NerfNavigationPlanner(model, density, nav, scene_bounds_xy(scene))
        return NerfNavigationController(model, planner, predictor.camera_config, cbf_config)
    raise ValueError(f"not a baseline controller: '{config.controller}'")
