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
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Optional, Sequence, Tuple, Union

import numpy as np
import numpy.typing as npt
from tqdm import tqdm

from nerfcbf_drake.nerf.map import CALIBRATION_KEY, NerfMap
from nerfcbf_drake.nerf.scan import ScanConfig, plan_viewpoints, point_triangle_distance
from nerfcbf_drake.safety.barrier import min_depth
from nerfcbf_drake.sensing.camera import (
    PinholeCameraConfig,
    cbf_camera_config,
    planar_poses_to_X_WC,
)
from nerfcbf_drake.sensing.drake_render import SceneRenderer

if TYPE_CHECKING:  # Annotations only.
    from nerfcbf_drake.scenes.scene import Scene
    from nerfcbf_drake.sensing.rig import CameraRig

# A seed for numpy's default_rng: one int, or several (a seed and a draw index).
Seed = Union[int, Sequence[int]]

DEFAULT_DELTA = 0.01
DEFAULT_CONFIDENCE = 0.95  # Probability over calibration sets that the map's risk is <= delta.
DEFAULT_VIEWS = 1000
CALIBRATION_SEED = 2024  # Seeds of the calibration views and the fresh coverage views differ.
COVERAGE_SEED = 4048


def query_poses(
    scene: "Scene",
    n: int,
    height: float,
    seed: Seed,
    config: Optional[ScanConfig] = None,
    min_clearance: float = 0.05,
) -> np.ndarray:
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
    nerf_map: NerfMap,
    scene: "Scene",
    X_WC: np.ndarray,
    camera_config: Optional[PinholeCameraConfig] = None,
    batch: int = 200,
    progress: bool = False,
    desc: str = "min-depth scores",
) -> np.ndarray:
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


def conformal_rank(n: int, delta: float, confidence: Optional[float] = DEFAULT_CONFIDENCE) -> int:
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


def conformal_upper_bound(
    scores: npt.ArrayLike, delta: float, confidence: Optional[float] = DEFAULT_CONFIDENCE
) -> float:
    """The `conformal_rank`-th smallest score (+inf if that rank exceeds n)."""
    scores = np.sort(np.asarray(scores, np.float64))
    k = conformal_rank(len(scores), delta, confidence)
    return float(scores[k - 1]) if k <= len(scores) else float("inf")


def _score_stats(scores: np.ndarray) -> dict[str, float]:
    return {
        f"score_{name}_m": float(np.percentile(scores, q))
        for name, q in (("p50", 50), ("p95", 95), ("p99", 99), ("max", 100))
    }


def calibrate_margin(
    nerf_map: NerfMap,
    scene: "Scene",
    height: float,
    delta: float = DEFAULT_DELTA,
    n_views: int = DEFAULT_VIEWS,
    seed: Seed = CALIBRATION_SEED,
    min_clearance: float = 0.05,
    confidence: Optional[float] = DEFAULT_CONFIDENCE,
    progress: bool = False,
    scan: Optional[ScanConfig] = None,
) -> dict[str, Any]:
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
    nerf_map: NerfMap,
    scene: "Scene",
    height: float,
    n_views: int = DEFAULT_VIEWS,
    seed: Seed = COVERAGE_SEED,
    min_clearance: float = 0.05,
    margin: Optional[float] = None,
    progress: bool = False,
    scan: Optional[ScanConfig] = None,
) -> dict[str, Any]:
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


# -- margins calibrated per range of the predicted minimum, in the barrier's own metric -------

# Lower edges (m) of the bins of the map's raw predicted minimum a table is calibrated on;
# the last bin is open. The near bin is where the filter stops the robot.
RANGE_BIN_EDGES = (0.0, 0.2, 0.35, 0.6, 1.0)
TABLES_KEY = "tables"  # Under CALIBRATION_KEY: table key -> `MarginTable.to_dict()`.
# The rigs whose barrier queries a build calibrates a table for (sensing.rig.make_rig names),
# with the most views drawn per calibration view of a bin: one camera's query is cheap, and
# the near bin (a raw minimum under 0.2 m) is under 1 % of query-like views in Room1.
TABLE_RIGS = {"front": 60, "ring4-tall": 20}
# Fresh views per bin a table's coverage is measured on (the near bins get fewer where the
# draws run out): more than 1000 in all.
COVERAGE_VIEWS_PER_BIN = 300


def table_key(metric: str, shape: Sequence[int]) -> str:
    """The metadata key of the table for `metric` minima of cameras of image `shape` (h, w):
    e.g. "range/100x120". One table per metric and image: it is calibrated on the minimum
    over its rig's cameras (the barrier's query), and applied alike to one camera's minimum,
    so that the minimum over cameras commutes with it."""
    return f"{metric}/{int(shape[0])}x{int(shape[1])}"


@dataclass
class MarginTable:
    """Margins by bin of the raw predicted minimum: a query whose raw minimum p falls in bin
    i is corrected to g(p) = p - margins[i], through the non-decreasing envelope
    G(p) = min over p' >= p of g(p') (<= g(p): never less conservative), floored at 0.

    Non-decreasing, so the minimum over pixels or cameras commutes with it; values at or
    beyond depth_max (nothing in range) stay as they are, as with one margin."""

    metric: str
    group: int
    shape: Tuple[int, int]
    edges: Tuple[float, ...]
    margins: Tuple[float, ...]

    @property
    def key(self) -> str:
        return table_key(self.metric, self.shape)

    def to_dict(self) -> dict:
        return {
            "metric": self.metric,
            "group": int(self.group),
            "shape": [int(v) for v in self.shape],
            "edges_m": [float(v) for v in self.edges],
            "margins_m": [float(v) for v in self.margins],
        }

    @classmethod
    def from_dict(cls, data: dict) -> "MarginTable":
        return cls(
            data["metric"],
            int(data["group"]),
            (int(data["shape"][0]), int(data["shape"][1])),
            tuple(float(v) for v in data["edges_m"]),
            tuple(float(v) for v in data["margins_m"]),
        )

    def shifted(self, extra: float) -> "MarginTable":
        """The table with every margin raised by `extra` >= 0 (the online margin's rise)."""
        return MarginTable(
            self.metric,
            self.group,
            self.shape,
            self.edges,
            tuple(m + max(float(extra), 0.0) for m in self.margins),
        )

    def _tails(self) -> np.ndarray:
        """(B,) min over the bins beyond bin i of (lower edge - margin): +inf for the last."""
        e, m = np.asarray(self.edges), np.asarray(self.margins)
        lows = np.r_[e[1:] - m[1:], np.inf]
        return np.minimum.accumulate(lows[::-1])[::-1]

    def bins(self, raw: npt.ArrayLike) -> np.ndarray:
        return np.clip(np.searchsorted(self.edges, raw, side="right") - 1, 0, len(self.edges) - 1)

    def apply(self, raw: npt.ArrayLike, depth_max: float) -> np.ndarray:
        """G(raw), floored at 0, where raw < depth_max; the rest (and NaN) unchanged. In
        float64, so that `raw_bound`'s guarantee holds exactly."""
        raw = np.asarray(raw, dtype=np.float64)
        values = np.nan_to_num(raw, nan=np.inf)
        i = self.bins(values)
        corrected = np.maximum(
            np.minimum(values - np.asarray(self.margins)[i], self._tails()[i]), 0.0
        )
        return np.where(raw < depth_max, corrected, raw)

    def raw_bound(self, upper: npt.ArrayLike) -> np.ndarray:
        """The least raw value b with G(p) >= upper for every p >= b (elementwise, to the
        float64 rounding of G, checked): a query told that raw minima beyond b do not
        matter returns min(upper, G(min)) exactly."""
        upper = np.asarray(upper, dtype=np.float64)
        e, m, tails = np.asarray(self.edges), np.asarray(self.margins), self._tails()
        out = np.full(upper.shape, np.inf)
        # Bins from the last down: the bound is in the first bin whose tail holds upper and
        # where p - margin reaches it before the bin ends.
        for i in range(len(e) - 1, -1, -1):
            hi = e[i + 1] if i + 1 < len(e) else np.inf
            b = np.maximum(e[i], upper + m[i])
            ok = (tails[i] >= upper) & (b < hi)
            out = np.where(ok, b, out)
        out = np.where(upper <= 0.0, 0.0, out)
        for _ in range(8):  # (upper + m) - m can round below upper: step up to where it holds.
            short = np.isfinite(out) & (self.apply(out, np.inf) < upper)
            if not short.any():
                break
            out[short] = np.nextafter(out[short], np.inf)
        return out


def _planar(X_WC: np.ndarray) -> np.ndarray:
    """(N, 4) [x, y, z, yaw] of level CBF-camera poses (the camera's z axis is forward)."""
    forward = X_WC[:, :3, 2]
    return np.c_[X_WC[:, :3, 3], np.arctan2(forward[:, 1], forward[:, 0])]


def _rig_minima(nerf_map: NerfMap, X: np.ndarray, rig: "CameraRig") -> np.ndarray:
    """(N,) the map's raw minimum over each pose's rig cameras X (N, K, 4, 4), in the rig's
    metric, as the filter queries it (before any margin), at most depth_max."""
    n, k = X.shape[:2]
    render = nerf_map.render_min_range if rig.metric == "range" else nerf_map.render_min_depth
    raw = render(X.reshape(n * k, 4, 4), rig.camera, group=k)
    return np.minimum(np.asarray(raw, np.float64), rig.camera.depth_max)


def _true_rig_minima(
    renderer: SceneRenderer, X: np.ndarray, rig: "CameraRig", batch: int = 50
) -> np.ndarray:
    from nerfcbf_drake.sensing.rig import range_factors

    n, k = X.shape[:2]
    factors = range_factors(rig.camera) if rig.metric == "range" else 1.0
    out = []
    for start in range(0, n, batch):
        depth = renderer.render_depth(X[start : start + batch].reshape(-1, 4, 4))
        mins = min_depth(depth * factors, rig.camera.depth_max)
        out.append(mins.reshape(-1, k).min(axis=1))
    return np.concatenate(out) if out else np.zeros(0)


def binned_views(
    nerf_map: NerfMap,
    scene: "Scene",
    height: float,
    rig: "CameraRig",
    per_bin: int,
    seed: int,
    edges: Sequence[float] = RANGE_BIN_EDGES,
    min_clearance: float = 0.05,
    scan: Optional[ScanConfig] = None,
    max_draws: Optional[int] = None,
    chunk: int = 2000,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Query-like views (`query_poses`) drawn until each bin of the map's raw rig minimum
    holds `per_bin` (or `max_draws`, default 20 x per_bin, are spent): (X (n, K, 4, 4), raw
    (n,), bin (n,)). Keeping the first `per_bin` of each bin keeps each bin's views an i.i.d.
    sample of the query distribution given the bin."""
    max_draws = max_draws or 20 * per_bin
    table = MarginTable(rig.metric, len(rig), rig.camera.shape, tuple(edges), (0.0,) * len(edges))
    kept_X, kept_raw, kept_bin = [], [], []
    counts = np.zeros(len(edges), int)
    drawn, index = 0, 0
    while drawn < max_draws and counts.min() < per_bin:
        n = min(chunk, max_draws - drawn)
        X = rig.X_WC(_planar(query_poses(scene, n, height, [seed, index], scan, min_clearance)))
        raw = _rig_minima(nerf_map, X, rig)
        b = table.bins(raw)
        for i in range(len(edges)):
            take = np.flatnonzero(b == i)[: max(per_bin - counts[i], 0)]
            counts[i] += len(take)
            kept_X.append(X[take])
            kept_raw.append(raw[take])
            kept_bin.append(b[take])
        drawn, index = drawn + n, index + 1
    return np.concatenate(kept_X), np.concatenate(kept_raw), np.concatenate(kept_bin)


def _bin_bounds(
    scores: np.ndarray,
    bins: np.ndarray,
    n_bins: int,
    delta: float,
    confidence: Optional[float],
) -> tuple[np.ndarray, np.ndarray]:
    """(bounds, views) per bin: the conformal bound of each bin's scores; a bin with too few
    views for the rank is pooled with the bins above it until the pool has enough."""
    bounds, views = np.full(n_bins, np.inf), np.zeros(n_bins, int)
    i = 0
    while i < n_bins:
        j = i
        while True:
            pool = scores[(bins >= i) & (bins <= j)]
            if conformal_rank(len(pool), delta, confidence) <= len(pool) or j == n_bins - 1:
                break
            j += 1
        bounds[i : j + 1] = conformal_upper_bound(pool, delta, confidence)
        views[i : j + 1] = len(pool)
        i = j + 1
    return bounds, views


def calibrate_margin_table(
    nerf_map: NerfMap,
    scene: "Scene",
    height: float,
    rig: "CameraRig",
    delta: float = DEFAULT_DELTA,
    views_per_bin: int = DEFAULT_VIEWS,
    seed: int = CALIBRATION_SEED,
    edges: Sequence[float] = RANGE_BIN_EDGES,
    min_clearance: float = 0.05,
    confidence: Optional[float] = DEFAULT_CONFIDENCE,
    scan: Optional[ScanConfig] = None,
    coverage_views: int = COVERAGE_VIEWS_PER_BIN,
    coverage_seed: int = COVERAGE_SEED,
    draws_per_view: int = 20,
) -> dict[str, Any]:
    """A `MarginTable` for `rig`'s barrier queries (its metric, the minimum over its cameras)
    calibrated per bin of the raw minimum on `views_per_bin` query-like views each (split
    conformal per bin: Mondrian, the bins set by the map's prediction alone), and its
    violations on up to `coverage_views` fresh views per bin (another seed; 0: none), at most
    `draws_per_view` x the views per bin drawn for each. Stored under the calibration's
    `TABLES_KEY`; returns the entry."""
    renderer = SceneRenderer(scene, rig.camera)
    X, raw, bins = binned_views(
        nerf_map,
        scene,
        height,
        rig,
        views_per_bin,
        seed,
        edges,
        min_clearance,
        scan,
        max_draws=draws_per_view * views_per_bin,
    )
    scores = raw - _true_rig_minima(renderer, X, rig)
    bounds, views = _bin_bounds(scores, bins, len(edges), delta, confidence)
    table = MarginTable(
        rig.metric,
        len(rig),
        (int(rig.camera.shape[0]), int(rig.camera.shape[1])),
        tuple(float(e) for e in edges),
        tuple(float(max(b, 0.0)) for b in bounds),
    )
    entry = {
        **table.to_dict(),
        "rig": rig.name,
        "conformal_bounds_m": [float(b) for b in bounds],
        "views": [int(v) for v in np.bincount(bins, minlength=len(edges))],
        "pooled_views": [int(v) for v in views],
        "delta": delta,
        "confidence": confidence,
        "seed": seed,
        "score_max_m": [
            float(scores[bins == i].max()) if np.any(bins == i) else None for i in range(len(edges))
        ],
    }
    if coverage_views:
        Xc, raw_c, bins_c = binned_views(
            nerf_map,
            scene,
            height,
            rig,
            coverage_views,
            coverage_seed,
            edges,
            min_clearance,
            scan,
            max_draws=draws_per_view * coverage_views,
        )
        scores_c = raw_c - _true_rig_minima(renderer, Xc, rig)
        over = scores_c > np.asarray(table.margins)[bins_c]
        entry["coverage"] = {
            "seed": coverage_seed,
            "views": [int(v) for v in np.bincount(bins_c, minlength=len(edges))],
            "violations": [int(over[bins_c == i].sum()) for i in range(len(edges))],
            "violation_rate": float(over.mean()) if len(over) else None,
        }
    calibration = nerf_map.metadata.setdefault(CALIBRATION_KEY, {})
    calibration.setdefault(TABLES_KEY, {})[table.key] = entry
    return entry


def margin_table(nerf_map: NerfMap, metric: str, shape: Sequence[int]) -> Optional[MarginTable]:
    """The map's calibrated table for these queries, or None (then one margin applies)."""
    entry = (
        nerf_map.metadata.get(CALIBRATION_KEY, {}).get(TABLES_KEY, {}).get(table_key(metric, shape))
    )
    return MarginTable.from_dict(entry) if entry else None
