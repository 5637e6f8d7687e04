"""A map measured against ground truth: held-out views, tracking, timings and the worst case.

`evaluate_map` runs every section and returns one dict (what `diagrams.evaluate_map` writes as
JSON); each section is a function of its own.

1. Held-out views: depth L1, hole fraction and min-depth error of the accelerated renderer
   against Drake's TRUE depth (never against the map's own renders), at the CBF resolution.
2. Tracking: a scripted run through the free space at 10 Hz; each frame is tracked from a
   motion-model guess (previous estimate composed with the commanded motion, plus odometry
   noise), with online mapping on keyframes; reports ATE RMSE against the true poses.
3. Timings: NSPredict for 1 / 10 / 100 candidates, tracking ms per frame, mapping ms per
   iteration.
4. Worst case: the paper's runs (forward at full magnitude into the wall the default start
   pose faces, single and double integrator, ground-truth foresight); the map's depth at the
   TRUE camera pose of every tick against Drake's true depth, per run and pooled, with the
   signed min-depth error (pred - true; positive = the map thinks the wall is farther).

Not part of `nerfcbf_drake.nerf`: the worst case runs closed-loop episodes
(`episode.worst_case_trajectories`), and the diagram loads `nerf`.
"""

import time
from typing import Any, Dict, Sequence

import numpy as np
import torch
from tqdm import tqdm

from nerfcbf_drake.nerf.accuracy import (
    ate_rmse,
    depth_metrics,
    heldout_poses,
    signed_min_depth_stats,
    tracking_trajectory,
)
from nerfcbf_drake.nerf.build import robot_heights
from nerfcbf_drake.nerf.map import NerfMap
from nerfcbf_drake.nerf.predictor import NerfPredictor
from nerfcbf_drake.scenes.scene import Scene
from nerfcbf_drake.sensing.camera import cbf_camera_config, planar_poses_to_X_WC
from nerfcbf_drake.sensing.drake_render import SceneRenderer
from nerfcbf_drake.sim.episode import worst_case_trajectories
from nerfcbf_drake.slam.core import NerfSlamCore, se3_exp_left
from nerfcbf_drake.timing import sample_ms

ODOMETRY_NOISE_M = 0.005  # meters per tick in x and y, added to the motion-model guess.
ODOMETRY_NOISE_RAD = 0.005  # radians of yaw per tick.
WORST_CASE_DYNAMICS = ("single", "double")  # the paper's worst-case runs.
MIN_DEPTH_TARGET_M = 0.03  # m: target for the |min-depth error| p95 along the worst-case runs.


def _median_ms(fn, repeats):
    return float(np.median(sample_ms(fn, repeats, warmup=True)))


def evaluate_heldout(nerf_map: NerfMap, scene: Scene, n_views: int, seed: int) -> dict:
    cam = cbf_camera_config()
    X = heldout_poses(scene, n_views, seed=seed, heights=robot_heights(scene))
    true = SceneRenderer(scene, cam).render_depth(X)
    t = time.perf_counter()
    pred = NerfPredictor(nerf_map, cam, margin=0.0).predict_depth(X)
    elapsed = time.perf_counter() - t
    return {**depth_metrics(pred, true, cam), "render_ms_per_view": 1e3 * elapsed / len(X)}


def _worst_case_metrics(pred, true, cam, X):
    true_min = np.where(np.isfinite(true) & (true > 0), true, np.inf).min(axis=(1, 2))
    # Once stopped at the wall the robot repeats one view: say how many views are distinct.
    distinct = len(np.unique(np.round(X[:, :3].reshape(len(X), -1), 4), axis=0))
    return {
        **depth_metrics(pred, true, cam),
        **signed_min_depth_stats(pred, true, cam),
        "true_min_depth_m": float(true_min.min()),
        "n_distinct_poses": distinct,
    }


def evaluate_worst_case(
    nerf_map: NerfMap,
    scene: Scene,
    seconds: float = 10.0,
    dynamics: Sequence[str] = WORST_CASE_DYNAMICS,
) -> dict:
    """The map along the worst-case runs, at the true poses (the run itself never sees the map).

    Returns:
        dict: one entry per dynamics and "pooled" (all ticks of all runs), each depth_metrics
        plus the signed min-depth error percentiles and the run's true min depth, and
        "target" (3 cm at the 95th percentile, pooled: MIN_DEPTH_TARGET_M).
    """
    cam = cbf_camera_config()
    renderer = SceneRenderer(scene, cam)
    predictor = NerfPredictor(nerf_map, cam, margin=0.0)
    runs = worst_case_trajectories(scene, dynamics, duration=seconds)
    out: Dict[str, Any] = {"seconds": seconds}
    preds, trues = [], []
    for name, X in runs.items():
        true = renderer.render_depth(X)
        pred = predictor.predict_depth(X)
        out[name] = _worst_case_metrics(pred, true, cam, X)
        preds.append(pred)
        trues.append(true)
    pooled = _worst_case_metrics(
        np.concatenate(preds), np.concatenate(trues), cam, np.concatenate(list(runs.values()))
    )
    out["pooled"] = pooled
    out["target"] = {
        "min_depth_err_p95_m": MIN_DEPTH_TARGET_M,
        "met": pooled["min_depth_err_p95"] <= MIN_DEPTH_TARGET_M,
    }
    return out


def evaluate_timings(nerf_map: NerfMap, scene: Scene, seed: int) -> dict:
    cam = cbf_camera_config()
    predictor = NerfPredictor(nerf_map, cam, margin=0.0)
    out = {}
    for n in (1, 10, 100):
        X = heldout_poses(scene, n, seed=seed + n, heights=robot_heights(scene), min_clearance=0)
        out[f"predict_{n}_ms"] = _median_ms(lambda: predictor.predict_depth(X), 10)
    return out


def evaluate_tracking(
    nerf_map: NerfMap,
    scene: Scene,
    seconds: float,
    mapping: bool,
    seed: int,
    progress: bool = False,
) -> dict:
    cam = cbf_camera_config()
    heights = robot_heights(scene)
    poses = tracking_trajectory(scene, seconds, height=heights[0] if heights else None, seed=seed)
    X_true = planar_poses_to_X_WC(poses)
    renderer = SceneRenderer(scene, cam)
    core = NerfSlamCore(nerf_map, cam)
    rng = np.random.default_rng(seed)
    estimates, track_s, map_s, map_iters = [X_true[0]], [], [], 0
    for k in tqdm(
        range(1, len(X_true)), desc="evaluate: tracking", unit=" frames", disable=not progress
    ):
        depth = renderer.render_depth(X_true[k : k + 1])[0]
        color = renderer.render_color(X_true[k : k + 1])[0]
        # Motion model: the commanded relative motion applied to the last estimate, + noise.
        relative = X_true[k] @ np.linalg.inv(X_true[k - 1])
        # The planar robot moves in x, y and yaw; its height is not commanded.
        noise = np.r_[
            rng.normal(0, ODOMETRY_NOISE_M, 2), 0, 0, 0, rng.normal(0, ODOMETRY_NOISE_RAD)
        ]
        guess = se3_exp_left(noise) @ relative @ estimates[-1]
        t = time.perf_counter()
        estimate = core.track(color, depth, guess)
        track_s.append(time.perf_counter() - t)
        estimates.append(estimate)
        core._frames_since_keyframe += 1
        if mapping and core.should_add_keyframe(estimate):
            t = time.perf_counter()
            core.add_keyframe(color, depth, estimate)
            core.map_step()
            map_s.append(time.perf_counter() - t)
            map_iters += core.mapping.iterations_per_call
    errors = np.linalg.norm(np.asarray(estimates)[:, :3, 3] - X_true[:, :3, 3], axis=1)
    return {
        "frames": len(X_true),
        "seconds": seconds,
        "online_mapping": mapping,
        "odometry_noise_m": ODOMETRY_NOISE_M,
        "odometry_noise_rad": ODOMETRY_NOISE_RAD,
        "ate_rmse_m": ate_rmse(estimates, X_true),
        "max_position_error_m": float(errors.max()),
        "track_ms_median": 1e3 * float(np.median(track_s)),
        "track_ms_p95": 1e3 * float(np.percentile(track_s, 95)),
        "keyframes": core.keyframe_count,
        "map_update_ms_median": 1e3 * float(np.median(map_s)) if map_s else None,
        "map_ms_per_iteration": (1e3 * float(np.sum(map_s)) / map_iters) if map_iters else None,
    }


def evaluate_map(
    nerf_map: NerfMap,
    scene: Scene,
    views: int = 100,
    seed: int = 2024,
    worst_case_seconds: float = 10.0,
    tracking_seconds: float = 60.0,
    mapping: bool = True,
    map_name: str = "",
    progress: bool = False,
) -> dict:
    """Every section for `nerf_map` on `scene`; a section with 0 seconds is left out.

    `progress` shows a tqdm bar over the sections (and one over the tracking frames).

    Returns:
        dict with "map", "scene", "threads", "map_metadata", "heldout", "worst_case",
        "timings" and "tracking" (JSON-ready once `evaluation.metrics.json_safe`).
    """
    result = {
        "map": map_name,
        "scene": scene.name,
        "threads": torch.get_num_threads(),
        "map_metadata": {k: v for k, v in nerf_map.metadata.items() if k != "heldout_history"},
    }
    sections = [("heldout", lambda: evaluate_heldout(nerf_map, scene, views, seed))]
    if worst_case_seconds > 0:
        sections.append(
            ("worst_case", lambda: evaluate_worst_case(nerf_map, scene, worst_case_seconds))
        )
    sections.append(("timings", lambda: evaluate_timings(nerf_map, scene, seed)))
    if tracking_seconds > 0:
        sections.append(
            (
                "tracking",
                lambda: evaluate_tracking(
                    nerf_map, scene, tracking_seconds, mapping, seed, progress
                ),
            )
        )
    with tqdm(total=len(sections), desc="evaluate", unit=" sections", disable=not progress) as bar:
        for name, run in sections:
            bar.set_postfix_str(name)
            result[name] = run()
            bar.update(1)
    return result
