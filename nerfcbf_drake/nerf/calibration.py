"""A calibrated min-depth margin for the map: split-conformal prediction on held-out views.

The visual CBF trusts one number per candidate image, its minimum depth. The map's error in
that number, scored signed as s = (map min depth) - (true min depth) (positive: the map puts
the nearest surface farther than it is, the unsafe side), is measured on n calibration views
drawn like the filter's queries: the CBF camera, level, at the robot's height, at random
free-space positions (off the scan's viewpoints, down to `min_clearance` from the nearest
surface) and yaws. By split conformal prediction, the k-th smallest score with
k = ceil((n + 1)(1 - delta)) bounds the score of a fresh exchangeable view with probability at
least 1 - delta (DESIGN.md §9) -- on average over calibration sets. One calibration set's
realised violation rate scatters around delta (measured: 1.2 % and 1.7 % on 1000 fresh views of
two freshly built maps at delta = 1 %), so by default the margin is calibration-conditional
(training-conditional conformal, Vovk 2012): F(s_(k)) of the k-th smallest of n exchangeable
continuous scores is Beta(k, n + 1 - k), and k is the smallest with
P(F(s_(k)) < 1 - delta) <= 1 - confidence, so that with probability >= `confidence` over the
calibration views this map's violation probability is at most delta (n = 1000, delta = 0.01,
confidence = 0.95: k = 996 instead of 991). `confidence=None` gives the marginal rule.
The margin is that bound, floored at 0 (a map that errs on the
safe side earns no credit); the NeRF predictor reports min depth minus the margin
(`NerfPredictor`), so h = d_c - min depth gets the margin added; ground-truth foresight has
none. k > n (too few views for delta) gives an infinite margin: nothing certified.

The calibration lives in the map's metadata under `map.CALIBRATION_KEY`; `coverage` measures
the violation rate actually achieved on fresh views (another seed).
"""

import math

import numpy as np
from tqdm import tqdm

from nerfcbf_drake.nerf.map import CALIBRATION_KEY
from nerfcbf_drake.nerf.scan import ScanConfig, plan_viewpoints, point_triangle_distance
from nerfcbf_drake.safety.barrier import min_depth
from nerfcbf_drake.sensing.camera import cbf_camera_config, planar_poses_to_X_WC
from nerfcbf_drake.sensing.drake_render import SceneRenderer

DEFAULT_DELTA = 0.01
DEFAULT_CONFIDENCE = 0.95  # Probability over calibration sets that the map's risk is <= delta.
DEFAULT_VIEWS = 1000
CALIBRATION_SEED = 2024  # Seeds of the calibration views and the fresh coverage views differ.
COVERAGE_SEED = 4048


def query_poses(scene, n, height, seed, config=None, min_clearance=0.05):
    """n level camera poses (n, 4, 4) at `height`, like the filter's candidate poses.

    Positions: a free viewpoint of the scan grid at that height plus a uniform offset of up
    to half the grid spacing per axis (so never a training position), kept when at least
    `min_clearance` from the mesh; the offset (< 0.32 m) cannot cross a surface from a
    viewpoint with the scan's 0.3 m clearance to end > 5 cm beyond it, so every position lies
    in the room's free space. Yaw uniform.
    """
    config = config or ScanConfig()
    rng = np.random.default_rng(seed)
    points = plan_viewpoints(scene, config, [height])
    layer = points[np.abs(points[:, 2] - height) < 1e-6]
    if not len(layer):
        raise ValueError(f"no free viewpoints at height {height} m")
    poses = np.zeros((0, 4))
    while len(poses) < n:
        m = 2 * (n - len(poses)) + 16
        pos = layer[rng.integers(0, len(layer), m)].copy()
        pos[:, :2] += rng.uniform(-0.5, 0.5, (m, 2)) * config.spacing
        yaw = rng.uniform(-np.pi, np.pi, m)
        clear = point_triangle_distance(pos, scene.vertices, scene.triangles) >= min_clearance
        poses = np.concatenate([poses, np.c_[pos, yaw][clear]])
    return planar_poses_to_X_WC(poses[:n])


def min_depth_scores(
    nerf_map, scene, X_WC, camera_config=None, batch=200, progress=False, desc="min-depth scores"
):
    """Signed min-depth errors (n,): the map's min depth (as the filter queries it, before any
    margin) minus the true one (Drake), both with the barrier's pixel rules (`progress`: a
    tqdm bar named `desc`)."""
    cam = camera_config or cbf_camera_config()
    renderer = SceneRenderer(scene, cam)
    scores = []
    with tqdm(total=len(X_WC), desc=desc, disable=not progress) as bar:
        for start in range(0, len(X_WC), batch):
            X = X_WC[start : start + batch]
            true = min_depth(renderer.render_depth(X), cam.depth_max)
            pred = np.minimum(nerf_map.render_min_depth(X, cam), cam.depth_max)
            scores.append(pred - true)
            bar.update(len(X))
    return np.concatenate(scores)


def conformal_rank(n, delta, confidence=DEFAULT_CONFIDENCE):
    """The rank k (1-based) of the calibration score that bounds a fresh view's score.

    confidence None: the marginal split-conformal rank ceil((n + 1)(1 - delta)). Otherwise the
    calibration-conditional rank: the smallest k with BetaCDF(1 - delta; k, n + 1 - k) <=
    1 - confidence. Either may exceed n (too few views): then nothing is certified."""
    if not 0.0 < delta < 1.0:
        raise ValueError(f"margin delta must lie in (0, 1), got {delta}")
    if confidence is None:
        return math.ceil((n + 1) * (1.0 - delta))
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"margin confidence must lie in (0, 1), got {confidence}")
    from scipy.stats import beta

    ks = np.arange(1, n + 1)
    ok = np.nonzero(beta.cdf(1.0 - delta, ks, n + 1 - ks) <= 1.0 - confidence)[0]
    return int(ks[ok[0]]) if len(ok) else n + 1


def conformal_upper_bound(scores, delta, confidence=DEFAULT_CONFIDENCE):
    """The `conformal_rank`-th smallest score (+inf if that rank exceeds n)."""
    scores = np.sort(np.asarray(scores, np.float64))
    k = conformal_rank(len(scores), delta, confidence)
    return float(scores[k - 1]) if k <= len(scores) else float("inf")


def _score_stats(scores):
    return {
        f"score_{name}_m": float(np.percentile(scores, q))
        for name, q in (("p50", 50), ("p95", 95), ("p99", 99), ("max", 100))
    }


def calibrate_margin(
    nerf_map,
    scene,
    height,
    delta=DEFAULT_DELTA,
    n_views=DEFAULT_VIEWS,
    seed=CALIBRATION_SEED,
    min_clearance=0.05,
    confidence=DEFAULT_CONFIDENCE,
    progress=False,
    scan=None,
):
    """Calibrates the map's margin on n_views query-like views; stores it in the metadata
    (`progress`: show a tqdm bar). `scan` is the ScanConfig the map was built with: the views
    lie in the region it explored (its radius), not beyond the map.

    Returns:
        the calibration dict (also `nerf_map.metadata[CALIBRATION_KEY]`).
    """
    X = query_poses(scene, n_views, height, seed, config=scan, min_clearance=min_clearance)
    scores = min_depth_scores(nerf_map, scene, X, progress=progress, desc="calibrate margin")
    bound = conformal_upper_bound(scores, delta, confidence)
    calibration = {
        "margin_m": max(bound, 0.0),
        "conformal_bound_m": bound,
        "delta": delta,
        "confidence": confidence,
        "rank": conformal_rank(len(scores), delta, confidence),
        "n_views": int(len(scores)),
        "seed": seed,
        "height_m": float(height),
        "min_clearance_m": min_clearance,
        **_score_stats(scores),
    }
    nerf_map.metadata[CALIBRATION_KEY] = calibration
    return calibration


def coverage(
    nerf_map,
    scene,
    height,
    n_views=DEFAULT_VIEWS,
    seed=COVERAGE_SEED,
    min_clearance=0.05,
    margin=None,
    progress=False,
    scan=None,
):
    """Violation rate of the margin on fresh views: the fraction whose score exceeds it
    (`progress`: show a tqdm bar; `scan` as in `calibrate_margin`)."""
    margin = nerf_map.calibrated_margin if margin is None else margin
    X = query_poses(scene, n_views, height, seed, config=scan, min_clearance=min_clearance)
    scores = min_depth_scores(nerf_map, scene, X, progress=progress, desc="margin coverage")
    violations = int((scores > margin).sum())
    return {
        "margin_m": margin,
        "n_views": int(len(scores)),
        "seed": seed,
        "violations": violations,
        "violation_rate": violations / len(scores),
        **_score_stats(scores),
    }
