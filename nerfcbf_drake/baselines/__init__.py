"""Baselines the paper compares against: a density CBF and NeRF-Navigation adapted to teleop.

Both are `safety.filter.SafetyController`s, with `VisualCbfFilter`'s ports (inputs `depth_image`,
`nominal_command`, `state_estimate`; outputs `command`, `diagnostics` named by
`safety.filter.DIAGNOSTIC_NAMES`), updating at the filter phase of the control tick, so the
diagram, the step logger and the viewer work unchanged.

Modules:
  * `density`: the point density sigma(x) both read (learned map or ground truth, one scale);
  * `density_cbf`: the density CBF (the visual CBF's search over h = d_c + sigma(x));
  * `astar`: the occupancy grid and A* that initialise NeRF-Navigation;
  * `nerf_navigation`: NeRF-Navigation's trajectory optimiser and its LeafSystem;
  * `settings`: NeRF-Navigation's settings (`NerfNavConfig`, no torch).

`make_density_cbf_controller` and `make_nerf_navigation_controller` build them from a
`TeleopConfig` (`registry.CONTROLLERS` names one factory for each).
"""

import dataclasses
import importlib
from typing import TYPE_CHECKING, Any, Optional, Tuple

# Imported now (numpy only): the function `astar` must shadow its module's name.
from nerfcbf_drake.baselines.astar import OccupancyGrid, astar

if TYPE_CHECKING:
    from nerfcbf_drake.baselines.density import DensityField
    from nerfcbf_drake.robots.dynamics import PlanarModel
    from nerfcbf_drake.safety.filter import SafetyController
    from nerfcbf_drake.safety.predictors import ObservationPredictor
    from nerfcbf_drake.scenes.scene import Scene

# A `config.TeleopConfig` where a function takes `config: Any` (importing it here would make
# an import cycle through the registry, which imports these factories).

# Each public name and the module holding it, imported on first use (PEP 562): a run's
# configuration reads `settings.NerfNavConfig` without loading torch.
_EXPORTS = {
    **dict.fromkeys(
        (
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
        ),
        "density",
    ),
    **dict.fromkeys(("DensityBarrier", "DensityCbfFilter", "make_density_cbf"), "density_cbf"),
    **dict.fromkeys(
        ("PUBLISHED_FIRST_ITERATIONS", "PUBLISHED_REPLAN_ITERATIONS", "NerfNavConfig"),
        "settings",
    ),
    **dict.fromkeys(
        (
            "NerfNavigationController",
            "NerfNavigationPlanner",
            "PlanInfo",
            "body_points",
            "rollout_torch",
        ),
        "nerf_navigation",
    ),
}

__all__ = [
    *_EXPORTS,
    "OccupancyGrid",
    "astar",
    "scene_bounds_xy",
    "make_density_cbf_controller",
    "make_nerf_navigation_controller",
]


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)


def scene_bounds_xy(scene: "Scene") -> Tuple[Tuple[float, float], Tuple[float, float]]:
    """((x_lo, y_lo), (x_hi, y_hi)) of `scene` plus 0.1 m: NeRF-Navigation's A* grid."""
    lo, hi = scene.bounds
    return (float(lo[0]) - 0.1, float(lo[1]) - 0.1), (float(hi[0]) + 0.1, float(hi[1]) + 0.1)


def _density(config: Any, predictor: "ObservationPredictor", scene: "Scene") -> "DensityField":
    """The density a baseline reads with `predictor` at the run's start height; the ground
    truth's grid is cached under the cache root (`cache.cache_dir("density")`)."""
    from nerfcbf_drake.baselines.density import density_for
    from nerfcbf_drake.cache import cache_dir
    from nerfcbf_drake.scenes.scene import default_start_pose

    z = float(config.start[2]) if config.start else float(default_start_pose(scene)[2])
    return density_for(predictor, scene, z, cache_dir=cache_dir("density"))


def make_density_cbf_controller(
    config: Any,
    model: "PlanarModel",
    predictor: "ObservationPredictor",
    scene: "Scene",
    density: Optional["DensityField"] = None,
) -> "SafetyController":
    """The density CBF of a `TeleopConfig` (its `cbf`: d_c in 1/m, alpha, the search budget)."""
    from nerfcbf_drake.baselines.density_cbf import DensityCbfFilter

    cbf_config = dataclasses.replace(config.cbf, seed=config.seed)
    density = density if density is not None else _density(config, predictor, scene)
    return DensityCbfFilter(model, predictor, density, cbf_config)


def make_nerf_navigation_controller(
    config: Any,
    model: "PlanarModel",
    predictor: "ObservationPredictor",
    scene: "Scene",
    density: Optional["DensityField"] = None,
) -> "SafetyController":
    """NeRF-Navigation with a `TeleopConfig`'s `nerf_nav` settings (seeded by the run)."""
    from nerfcbf_drake.baselines.nerf_navigation import (
        NerfNavigationController,
        NerfNavigationPlanner,
    )

    cbf_config = dataclasses.replace(config.cbf, seed=config.seed)
    density = density if density is not None else _density(config, predictor, scene)
    nav = dataclasses.replace(config.nerf_nav, seed=config.seed)
    planner = NerfNavigationPlanner(model, density, nav, scene_bounds_xy(scene))
    return NerfNavigationController(model, planner, predictor.camera_config, cbf_config)
