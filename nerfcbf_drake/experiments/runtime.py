"""Runtime on this machine: the filter's step with a safe nominal and with a 10-candidate batch,
one predicted image, and NeRF-Navigation's first plan and replans (the paper's runtime claims,
Section V-B), measured outside the diagram with `timing.sample_ms`."""

import dataclasses
import math
from typing import TYPE_CHECKING

import numpy as np

from nerfcbf_drake.baselines import scene_bounds_xy
from nerfcbf_drake.baselines.density import density_for
from nerfcbf_drake.baselines.nerf_navigation import (
    PUBLISHED_FIRST_ITERATIONS,
    PUBLISHED_REPLAN_ITERATIONS,
    NerfNavigationPlanner,
)

if TYPE_CHECKING:
    from nerfcbf_drake.experiments.plan import PaperSetup
    from nerfcbf_drake.safety.predictors import ObservationPredictor
    from nerfcbf_drake.scenes.scene import Scene
    from nerfcbf_drake.sensing.camera import PinholeCameraConfig


def offline_predictor(
    name: str, scene: "Scene", camera: "PinholeCameraConfig"
) -> "ObservationPredictor":
    """A predictor outside the diagram (runtime table, density slices): for "nerf", the map
    the diagram would load (`diagram.load_nerf_map`), without online mapping."""
    from nerfcbf_drake.sim import diagram

    if name == "nerf":
        return diagram.make_predictor(name, scene, camera, nerf_map=diagram.load_nerf_map(scene))
    return diagram.make_predictor(name, scene, camera)


def measure_runtime(setup: "PaperSetup", repeats: int) -> dict:
    """Filter and NeRF-Navigation step times on this machine (median, p95 in ms), outside the
    diagram: micro-benchmarks, not episodes."""
    from nerfcbf_drake.robots.dynamics import make_model
    from nerfcbf_drake.safety.cbf import CbfConfig, VisualCbf
    from nerfcbf_drake.sensing.camera import cbf_camera_config, planar_poses_to_X_WC
    from nerfcbf_drake.sensing.drake_render import SceneRenderer
    from nerfcbf_drake.timing import sample_ms

    def timed(fn, n):
        samples = sample_ms(fn, n)
        return {
            "median_ms": float(np.median(samples)),
            "p95_ms": float(np.percentile(samples, 95)),
            "n": n,
        }

    camera = cbf_camera_config()
    truth = SceneRenderer(setup.scene, camera)
    model = make_model("single")
    start = setup.start.copy()
    heading = np.array([math.cos(start[3]), math.sin(start[3]), 0.0, 0.0])
    # The wall straight ahead: the centre pixel's depth (the image's minimum is the floor).
    ahead = truth.render_depth(planar_poses_to_X_WC(start[None]))[0]
    wall = float(ahead[ahead.shape[0] // 2, ahead.shape[1] // 2])
    near = start + heading * (wall - 0.2)  # 0.2 m from the wall, nominal 1 m/s: unsafe.
    u0 = np.array([1.0, 0.0, 0.0])
    out = {}
    for predictor_name in setup.predictors:
        predictor = offline_predictor(predictor_name, setup.scene, camera)
        cbf = VisualCbf(model, predictor, CbfConfig(search="paper"))
        depth_far = truth.render_depth(planar_poses_to_X_WC(start[None]))[0]
        depth_near = truth.render_depth(planar_poses_to_X_WC(near[None]))[0]
        far_result = cbf.solve(depth_far, u0, start)
        near_result = cbf.solve(depth_near, u0, near)
        row = {
            "nominal_safe": timed(lambda: cbf.solve(depth_far, u0, start), repeats),
            "nominal_safe_candidates": far_result.candidates,
            "batch_10": timed(lambda: cbf.solve(depth_near, u0, near), repeats),
            "batch_10_candidates": near_result.candidates,
            "render_1": timed(
                lambda: predictor.predict_depth(planar_poses_to_X_WC(start[None])), repeats
            ),
        }
        density = density_for(predictor, setup.scene, float(start[2]), cache_dir=setup.cache_dir)
        for dynamics in ("single", "double"):
            nav_model = make_model(dynamics)
            x = np.zeros(nav_model.state_size)
            x[:4] = start
            planner = NerfNavigationPlanner(
                nav_model, density, setup.plan.nav, scene_bounds_xy(setup.scene)
            )
            _, first = planner.plan(x, u0)
            replans = [planner.plan(x, u0)[1].compute_ms for _ in range(max(3, repeats // 5))]
            entry = {
                "first_plan_ms": first.compute_ms,
                "first_iterations": setup.plan.nav.first_iterations,
                "replan_median_ms": float(np.median(replans)),
                "replan_iterations": setup.plan.nav.replan_iterations,
            }
            if setup.plan.published_nav_timing:
                published = dataclasses.replace(
                    setup.plan.nav,
                    first_iterations=PUBLISHED_FIRST_ITERATIONS,
                    replan_iterations=PUBLISHED_REPLAN_ITERATIONS,
                    horizon_s=2.0,
                )
                planner = NerfNavigationPlanner(
                    nav_model, density, published, scene_bounds_xy(setup.scene)
                )
                _, first = planner.plan(x, u0)
                _, replan = planner.plan(x, u0)
                entry["published_first_plan_ms"] = first.compute_ms
                entry["published_first_iterations"] = published.first_iterations
                entry["published_replan_ms"] = replan.compute_ms
                entry["published_replan_iterations"] = published.replan_iterations
            row[f"nerf_nav_{dynamics}"] = entry
        out[predictor_name] = row
    return out
