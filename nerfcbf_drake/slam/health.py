"""Tracking health and map staleness: when the SLAM estimate (or the map) must not be trusted.

`TrackingHealthMonitor` judges each tracked frame by four tests:
  * blank frame: fewer than `blank_valid_fraction` of the depth pixels hold a measurement --
    a return (finite, > 0) or +inf (nothing within the sensor's range, as Drake reports it;
    0 and NaN are no data) -- or the colour image is all black: a covered, unplugged or
    blinded camera (a fault);
  * sparse view: fewer than `min_valid_fraction` of the pixels hold a return, the rest
    measured (open sky, or open space beyond the sensor's range, outdoors; a real sensor
    that reports nothing in range as 0, like the `depth_noise` presets, gives a blank frame
    there instead): too little to verify the pose, so the frame is unverified (below), not a
    fault;
  * inlier fraction: of the back-projected pixels sampled for tracking, the share whose SDF
    residual after the optimisation is below `inlier_threshold` (the map explains them);
    points on a new object -- in the frame's stale region and where the map holds free space
    (farther than its truncation from every mapped surface), e.g. a box put down after
    mapping -- are left out while the rest are at least `min_explained_points` of the sample,
    once the pose is not in doubt (not suspicious, or confirmed by relocalisation): the map
    cannot explain the world's change;
  * residual: the median |SDF residual| of those inliers against its running level (an
    exponential average over healthy frames): above `residual_ratio` times the level (and
    above `residual_floor`), the alignment has slid into a wrong minimum;
  * motion model: the tracked pose against the motion model's prediction (previous estimate
    advanced with the applied command), beyond `motion_translation` or `motion_yaw`: the pose
    jumped (a kidnap, wheel slip, a collision, a tracking divergence);
  * stale view: the frame's stale region (below) holds more than `max_stale_fraction` of its
    depth returns: the map agrees with almost none of the view (a new object filling it, or a
    pose that only seems to fit), so neither the pose nor the map is to be trusted;
  * unexplored space: the sampled points whose pixels reach space the map never observed
    (its render there ends at the boundary of unobserved space, `NerfSlamCore.
    unexplored_pixels`: a region the build left out, or beyond what it explored) are left
    out of every test; a view left with fewer than `min_mapped_points` of its sample is
    unverified: the motion model carries the pose, and the frame passes while the dead
    reckoning since the last verified frame stays within `dead_reckoning_translation` /
    `dead_reckoning_yaw` (so mapping can take it as a keyframe and open the region), and
    fails beyond. An unverified frame neither clears a fault nor moves the levels;
  * odometry agreement: the tracked motion over the last `odometry_window` seconds against
    the odometry's (the applied commands integrated through the plant model, never corrected
    by tracking) over the same frames: beyond `odometry_translation` / `odometry_yaw` plus
    `odometry_rate` of the distance driven / angle turned, the estimate has drifted (a slow
    slide along a direction the view barely constrains: each tick within the motion test,
    0.2 rad of yaw in 2 s in all, in open outdoor scenes), and the frame fails; the estimate
    then takes the odometry's motion over the window (`NerfSlam`), so a drift the map cannot
    see is bounded by the odometry's. A frame that adopts a relocalised pose starts a new
    window, and so does one that fails the motion test (a jump: kidnap or slip, which the
    tracker is right about) where the view supports the jump (`NerfSlam._jump_supported`);
  * relocalisation: a frame whose inlier fraction falls more than `inlier_drop` below its own
    running level (an exponential average over healthy frames, like the residual's) is
    suspicious (`suspicious`), and the caller relocalises it (`slam.relocalise`: a grid of
    poses around the tracked one, then Gauss-Newton). `relocalisation_verdict` judges the
    result: a pose more than `agree_translation` / `agree_yaw` away that explains at least
    `relocalise_gain` more of the points is adopted, and the frame fails ("tracking
    diverged": the tracker had settled in a wrong minimum, e.g. after a jump larger than its
    outlier band, which the motion-model test cannot see because the wrong pose *is* the
    motion model's) -- provided the map rendered there also agrees with the view at least as
    well as at the tracked pose and almost everywhere (stale region at most
    `adopt_max_stale_fraction` of the returns; `NerfSlam`: on a view half filled by a new
    object the search fits its points to a mapped wall elsewhere); a relocalised pose that is
    not back to the normal level, or fails that check, is not adopted and fails the frame
    ("lost"); a search that finds the tracked pose again confirms it (the map explains
    less of this view, e.g. something new is in it: the staleness monitor's business, not a
    tracking fault), and the frame is judged by the other tests alone.
A failing frame makes tracking unhealthy at once; it is healthy again only after
`recover_frames` consecutive good frames (hysteresis: one lucky frame does not clear a fault).

`StalenessConfig` says where the map disagrees with the current image beyond the noise: a pixel
disagrees when |observed − map rendered at the estimated pose| > max(`floor`, `sigmas` σ(z)),
σ(z) the depth sensor's axial noise at the observed depth. Disagreeing pixels count as stale
only inside a region (`stale_region`): the mask opened by a `opening` × `opening` square
(erosion then dilation), which removes what is thinner than that -- the one- or two-pixel
seams along depth edges, where a 4 cm-voxel map at sub-voxel pose error puts the edge one
pixel off, and isolated flying pixels -- and then only its 8-connected components of at least
`min_pixels` pixels. The frame is stale when such a region exists (so at least `min_pixels`
stale pixels): something the size of an object, not of an edge, disagrees.

`SLAM_HEALTH_NAMES` names `NerfSlam`'s `tracking_health` output (and the log's `slam_*`
columns).
"""

from dataclasses import dataclass
from typing import Callable, List, Optional, Tuple

import numpy as np
from scipy import ndimage

SLAM_HEALTH_NAMES = (
    "tracking_ok",  # 1 healthy, 0 not (after hysteresis).
    "frame_ok",  # 1 when this frame passed every test.
    "valid_fraction",  # depth pixels with a return.
    "inlier_fraction",  # sampled pixels the map explains after tracking.
    "residual",  # median |sdf| of the inliers (m).
    "residual_level",  # its running level over healthy frames (m).
    "motion_error",  # tracked vs motion-model translation (m).
    "motion_yaw_error",  # tracked vs motion-model yaw (rad).
    "stale_pixels",  # pixels where the map disagrees with the image beyond the noise.
    "stale_fraction",  # the same as a fraction of the depth pixels with a return.
    "inlier_level",  # the inlier fraction's running level over healthy frames.
    "relocalised",  # 0 not tried, 1 confirmed the tracked pose, 2 adopted (diverged), 3 lost.
    "relocalise_distance",  # relocalised vs tracked translation (m); NaN when not tried.
    "margin",  # the map's min-depth margin in effect (m; `slam.online_margin`).
    "margin_score",  # this frame's live score: map min depth - observed min depth (m).
    "unexplored_fraction",  # sampled points reaching unobserved space; NaN: no observed grid.
    "unverified",  # 1 when the view could not verify the pose (dead reckoning), 0 when it did.
    "odometry_error",  # tracked vs odometry translation over the window (m).
    "odometry_yaw_error",  # likewise, yaw (rad).
    # times the map grew past its box so far (`NerfMap.cover`: a dense map's window moved with
    # the robot, a block map's grid extended).
    "window_moves",
)
RELOCALISE_CODES = {"": 0.0, "confirmed": 1.0, "diverged": 2.0, "lost": 3.0}


@dataclass
class TrackingHealthConfig:
    """Thresholds of `TrackingHealthMonitor` (see the module docstring)."""

    # Fewer depth returns than this share of the pixels: blank (a fault). Fewer than
    # `min_valid_fraction`: a sparse view, unverified (dead reckoning).
    blank_valid_fraction: float = 0.002
    min_valid_fraction: float = 0.05
    inlier_threshold: float = 0.05  # m.
    min_inlier_fraction: float = 0.3
    residual_ratio: float = 4.0
    residual_floor: float = 0.02  # m.
    level_rate: float = 0.1  # weight of a healthy frame in the running residual level.
    motion_translation: float = 0.08  # m per tick.
    motion_yaw: float = 0.15  # rad per tick.
    recover_frames: int = 3
    inlier_drop: float = 0.15  # below the running inlier level by more: relocalise.
    agree_translation: float = 0.03  # m: a relocalised pose this close confirms the tracked...
    agree_yaw: float = 0.05  # rad: ...one.
    relocalise_gain: float = 0.05  # inlier fraction a relocalised pose must gain to be adopted.
    # Points on a new object (seen where the map holds free space) are left out of the inlier
    # fraction when the rest are at least this share of the sample (slam.system: new objects).
    min_explained_points: float = 0.5
    # A frame whose stale region holds more than this share of its depth returns fails: the
    # map agrees with almost none of the view, so neither the pose nor the map is to trust.
    max_stale_fraction: float = 0.9
    # A relocalised pose is adopted only where the map's stale region holds at most this share
    # of the view (and no more than at the tracked pose): a kidnap in an unchanged world fits
    # almost everywhere; a pose that only fits a new object to a mapped wall does not.
    adopt_max_stale_fraction: float = 0.1
    # A view whose sampled points reach space the map never observed (`NerfSlamCore.
    # unexplored_pixels`) is judged on the rest; with fewer than this share of the sample
    # left it cannot verify the pose ("unverified"): the motion model carries the estimate,
    # for at most `dead_reckoning_translation` / `dead_reckoning_yaw` since the last verified
    # frame. Within that the frame passes (and may become a keyframe, so mapping explores
    # the region); beyond, it fails.
    min_mapped_points: float = 0.15
    dead_reckoning_translation: float = 0.1  # m.
    dead_reckoning_yaw: float = 0.15  # rad.
    # Odometry agreement (module docstring): over the last `odometry_window` seconds (0: off)
    # the tracked motion may differ from the odometry's by the floors plus `odometry_rate` of
    # the distance driven / angle turned. Set them to the robot's odometry accuracy; the
    # simulated odometry is exact.
    odometry_window: float = 2.0  # s.
    odometry_translation: float = 0.05  # m.
    odometry_yaw: float = 0.05  # rad.
    odometry_rate: float = 0.05

    def validate(self) -> None:
        """Raises ValueError naming the key of a value out of range."""
        if not 0.0 <= self.blank_valid_fraction <= self.min_valid_fraction:
            raise ValueError(
                f"tracking health needs 0 <= blank_valid_fraction <= "
                f"min_valid_fraction, got {self.blank_valid_fraction} and "
                f"{self.min_valid_fraction}"
            )
        if not (np.isfinite(self.odometry_window) and self.odometry_window >= 0):
            raise ValueError(
                f"tracking health odometry_window must be >= 0 s (0: off), got "
                f"{self.odometry_window}"
            )
        for name in (
            "min_valid_fraction",
            "odometry_rate",
            "min_inlier_fraction",
            "level_rate",
            "inlier_drop",
            "relocalise_gain",
            "min_explained_points",
            "max_stale_fraction",
            "adopt_max_stale_fraction",
            "min_mapped_points",
        ):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"tracking health {name} must be in [0, 1], got {value}")
        for name in (
            "inlier_threshold",
            "residual_ratio",
            "residual_floor",
            "motion_translation",
            "motion_yaw",
            "agree_translation",
            "agree_yaw",
            "dead_reckoning_translation",
            "dead_reckoning_yaw",
            "odometry_translation",
            "odometry_yaw",
        ):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"tracking health {name} must be > 0, got {value}")
        if self.recover_frames < 1:
            raise ValueError(
                f"tracking health recover_frames must be >= 1, got {self.recover_frames}"
            )


@dataclass
class StalenessConfig:
    """Thresholds of the staleness monitor (see the module docstring)."""

    floor: float = 0.03  # m.
    sigmas: float = 3.0
    min_pixels: int = 40  # smallest stale region, of the 120x68 CBF image: ~0.5 %.
    opening: int = 3  # px; disagreement thinner than this is an edge seam, not a region.
    # A stale view is keyframed again only when its stale region grew to this many times
    # (and by at least min_pixels over) the smallest region since its last stale keyframe:
    # something new came into view. Otherwise mapping's own keyframe policy carries on.
    regrow: float = 1.5
    enabled: bool = True


def blank_frame(
    color: Optional[np.ndarray], depth: np.ndarray, min_valid_fraction: float
) -> Tuple[bool, float]:
    """(blank, valid fraction): fewer than `min_valid_fraction` of the pixels measured (a
    return, or +inf: nothing in range), or an all-black colour image; the valid fraction is
    the share of pixels with a return."""
    depth = np.asarray(depth)
    returns = np.isfinite(depth) & (depth > 0)
    valid = float(np.mean(returns)) if depth.size else 0.0
    measured = float(np.mean(returns | (depth == np.inf))) if depth.size else 0.0
    black = color is not None and np.asarray(color).size > 0 and not np.any(color)
    return bool(measured < min_valid_fraction or black), valid


def planar_motion_disagreement(
    tracked_old: np.ndarray,
    tracked_now: np.ndarray,
    odometry_old: np.ndarray,
    odometry_now: np.ndarray,
) -> Tuple[float, float]:
    """(translation m, |yaw| rad) between two planar motions: the tracked one from pose
    `tracked_old` to `tracked_now` and the odometry's from `odometry_old` to `odometry_now`,
    each (x, y, z, yaw) and compared in its own start frame (so a yaw error made before the
    window does not count as translation in it)."""
    d_t = _in_frame(tracked_old, tracked_now)
    d_o = _in_frame(odometry_old, odometry_now)
    yaw = np.angle(
        np.exp(1j * ((tracked_now[3] - tracked_old[3]) - (odometry_now[3] - odometry_old[3])))
    )
    return float(np.linalg.norm(d_t - d_o)), abs(float(yaw))


def _in_frame(old: np.ndarray, now: np.ndarray) -> np.ndarray:
    """The planar displacement old -> now in old's heading frame."""
    c, s = np.cos(old[3]), np.sin(old[3])
    dx, dy = now[0] - old[0], now[1] - old[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy])


def apply_planar_motion(
    tracked_old: np.ndarray, odometry_old: np.ndarray, odometry_now: np.ndarray
) -> np.ndarray:
    """The (x, y, yaw) that `tracked_old` reaches with the odometry's motion from
    `odometry_old` to `odometry_now` (the estimate of a frame that failed the odometry test)."""
    d = _in_frame(odometry_old, odometry_now)
    c, s = np.cos(tracked_old[3]), np.sin(tracked_old[3])
    return np.array(
        [
            tracked_old[0] + c * d[0] - s * d[1],
            tracked_old[1] + s * d[0] + c * d[1],
            tracked_old[3] + (odometry_now[3] - odometry_old[3]),
        ]
    )


def stale_pixels(
    observed: np.ndarray,
    rendered: np.ndarray,
    config: StalenessConfig,
    sigma: Optional[Callable[[np.ndarray], np.ndarray]] = None,
) -> np.ndarray:
    """Bool mask of the pixels where the map disagrees with the observation beyond the noise.

    Only pixels with a return count (a hole says nothing). A map that renders no surface
    (+inf) where the image has one is stale there; an image return beyond the map's surface
    (something was removed) is stale too.
    """
    observed = np.asarray(observed, dtype=np.float64)
    rendered = np.asarray(rendered, dtype=np.float64)
    valid = np.isfinite(observed) & (observed > 0)
    z = np.where(valid, observed, 0.0)
    tolerance = np.full_like(z, config.floor)
    if sigma is not None:
        tolerance = np.maximum(tolerance, config.sigmas * np.asarray(sigma(z), np.float64))
    with np.errstate(invalid="ignore"):
        differ = ~(np.abs(rendered - z) <= tolerance)  # NaN/inf in the render: differ.
    return valid & differ


def stale_region(differ: np.ndarray, config: StalenessConfig) -> np.ndarray:
    """The stale pixels of a disagreement mask (`stale_pixels`): its opening by a
    `config.opening`-pixel square, keeping the 8-connected components of at least
    `config.min_pixels` pixels (see the module docstring)."""
    differ = np.asarray(differ, dtype=bool)
    if config.opening > 1:
        square = np.ones((config.opening, config.opening), dtype=bool)
        differ = ndimage.binary_opening(differ, structure=square)
    labels, n = ndimage.label(differ, structure=np.ones((3, 3), dtype=bool))
    if n == 0:
        return differ
    sizes = np.bincount(labels.reshape(-1), minlength=n + 1)
    keep = sizes >= config.min_pixels
    keep[0] = False
    return keep[labels]


class TrackingHealthMonitor:
    """The tests of the module docstring with hysteresis; plain Python state."""

    def __init__(self, config: Optional[TrackingHealthConfig] = None) -> None:
        self.config = config or TrackingHealthConfig()
        self.config.validate()
        self.ok = True
        self.good_run = self.config.recover_frames
        self.level = np.nan  # running residual level (m); NaN until the first healthy frame.
        self.inlier_level = np.nan  # running inlier fraction, likewise.
        self.reason = ""
        self.frames = 0
        self.bad_frames = 0
        self.frame_ok = True
        self.fit_failed = False  # The last frame's alignment failed (update).
        self.unverified = False  # The last frame could not verify the pose (update).
        self.drifted = False  # The last frame failed the odometry test (update).

    def suspicious(self, inlier_fraction: float) -> bool:
        """Whether the inlier fraction fell more than `inlier_drop` below its running level
        (the caller should relocalise; no level yet: not suspicious)."""
        return bool(
            np.isfinite(self.inlier_level)
            and not inlier_fraction >= self.inlier_level - self.config.inlier_drop
        )

    def odometry_drifted(
        self, translation: float, yaw: float, distance: float, turned: float
    ) -> bool:
        """Whether the tracked motion over the window differs from the odometry's beyond
        the floors plus `odometry_rate` of the distance driven / the angle turned."""
        c = self.config
        return bool(
            not translation <= c.odometry_translation + c.odometry_rate * distance
            or not yaw <= c.odometry_yaw + c.odometry_rate * turned
        )

    def relocalisation_verdict(
        self, tracked_inliers: float, relocalised_inliers: float, translation: float, yaw: float
    ) -> Tuple[str, str]:
        """(verdict, reason) of a suspicious frame's relocalisation (module docstring).

        A relocalised pose more than `agree_translation` / `agree_yaw` from the tracked one
        that explains at least `relocalise_gain` more of the points replaces it and fails the
        frame: "diverged" when its inlier fraction is back within `inlier_drop` of the
        running level, "lost" when not. Otherwise "confirmed": the search found nothing
        better than the tracked pose (reason "")."""
        c = self.config
        better = relocalised_inliers >= tracked_inliers + c.relocalise_gain
        elsewhere = translation > c.agree_translation or yaw > c.agree_yaw
        if not (better and elsewhere):
            return "confirmed", ""
        level = self.inlier_level if np.isfinite(self.inlier_level) else 1.0
        moved = (
            f"relocalised {100 * translation:.1f} cm / {yaw:.2f} rad away, inlier "
            f"fraction {tracked_inliers:.2f} -> {relocalised_inliers:.2f}"
        )
        if relocalised_inliers >= level - c.inlier_drop:
            return "diverged", f"tracking diverged: {moved}"
        return "lost", f"tracking lost: {moved}, below its level {level:.2f}"

    def update(
        self,
        valid_fraction: float,
        blank: bool,
        inlier_fraction: float,
        residual: float,
        motion_error: float,
        motion_yaw_error: float,
        divergence: str = "",
        stale_fraction: float = 0.0,
        unverified: bool = False,
        dead_reckoning: Tuple[float, float] = (0.0, 0.0),
        unverified_why: str = "it reaches beyond the mapped space",
        odometry: Optional[Tuple[float, float, float, float, float]] = None,
    ) -> bool:
        """Judges one frame; returns `ok` after hysteresis and sets `reason` when not.

        `divergence`: a reason from `relocalisation_verdict` ("" when none) fails the frame.
        `stale_fraction`: the frame's stale region as a share of its depth returns (less
        what reaches unexplored space). `unverified`: too little of the view lies in mapped
        space to judge the fit (`min_mapped_points`); the frame then passes while
        `dead_reckoning` (m, rad: the motion model's pose against the last verified frame's)
        is within its limits, and neither counts toward recovery nor moves the levels;
        `unverified_why` says why in the reason. `odometry`: (translation m, yaw rad, distance
        driven m, angle turned rad, window s) of the odometry test (`planar_motion_
        disagreement` over the window), None when it does not apply to this frame."""
        reasons = [divergence] if divergence and not blank else []
        fit_failed = False
        self.drifted = False
        self.unverified = bool(unverified and not blank)
        if blank:
            reasons.append(f"blank frame ({100 * valid_fraction:.0f} % depth returns)")
        elif self.unverified:
            reasons += self._dead_reckoning_reasons(dead_reckoning, unverified_why)
        else:
            fit_reasons, fit_failed = self._fit_reasons(
                inlier_fraction, residual, motion_error, motion_yaw_error, stale_fraction, odometry
            )
            reasons += fit_reasons
        # The alignment itself failed (not only the motion model's test): its pose is no
        # measurement, and the caller keeps the motion model's (NerfSlam, which does the
        # same for a "lost" relocalisation).
        self.fit_failed = fit_failed
        self.frames += 1
        self.frame_ok = not reasons
        if self.frame_ok and self.unverified:
            pass  # No evidence either way: the verdict and the levels stand.
        elif self.frame_ok:
            self._healthy_frame(residual, inlier_fraction)
        else:
            self.bad_frames += 1
            self.good_run = 0
            self.ok = False
            self.reason = "; ".join(reasons)
        return self.ok

    def _dead_reckoning_reasons(self, dead_reckoning: Tuple[float, float], why: str) -> List[str]:
        """An unverified frame fails once dead reckoning went beyond its limits."""
        c = self.config
        distance, yaw = dead_reckoning
        if distance <= c.dead_reckoning_translation and yaw <= c.dead_reckoning_yaw:
            return []
        return [
            f"view unverified ({why}) after {100 * distance:.1f} cm / {yaw:.2f} rad of dead "
            "reckoning"
        ]

    def _fit_reasons(
        self,
        inlier_fraction: float,
        residual: float,
        motion_error: float,
        motion_yaw_error: float,
        stale_fraction: float,
        odometry: Optional[Tuple[float, float, float, float, float]],
    ) -> Tuple[List[str], bool]:
        """(reasons, whether the alignment itself failed) of a verified frame's tests: the
        inlier fraction, the residual against its running level, the motion model, the
        odometry and the staleness (the module docstring)."""
        c = self.config
        reasons, fit_failed = [], False
        if not inlier_fraction >= c.min_inlier_fraction:
            reasons.append(f"inlier fraction {inlier_fraction:.2f} < {c.min_inlier_fraction:g}")
            fit_failed = True
        limit = (
            max(c.residual_floor, c.residual_ratio * self.level)
            if np.isfinite(self.level)
            else c.residual_floor * c.residual_ratio
        )
        if not residual <= limit:
            reasons.append(f"residual {100 * residual:.1f} cm > {100 * limit:.1f} cm")
            fit_failed = True
        if not motion_error <= c.motion_translation:
            reasons.append(f"pose {100 * motion_error:.1f} cm from the motion model")
        if not motion_yaw_error <= c.motion_yaw:
            reasons.append(f"yaw {motion_yaw_error:.2f} rad from the motion model")
        reasons += self._odometry_reasons(odometry)
        if stale_fraction > c.max_stale_fraction:
            reasons.append(f"the map disagrees with {100 * stale_fraction:.0f} % of the view")
            fit_failed = True
        return reasons, fit_failed

    def _odometry_reasons(
        self, odometry: Optional[Tuple[float, float, float, float, float]]
    ) -> List[str]:
        """The odometry test of a verified frame (sets `drifted`)."""
        self.drifted = odometry is not None and self.odometry_drifted(*odometry[:4])
        if not self.drifted or odometry is None:
            return []
        translation, yaw, distance, turned, window = odometry
        return [
            f"pose drifted {100 * translation:.1f} cm / {yaw:.2f} rad from the odometry over "
            f"{window:.1f} s ({distance:.2f} m driven, {turned:.2f} rad turned)"
        ]

    def _healthy_frame(self, residual: float, inlier_fraction: float) -> None:
        """A passing verified frame moves the running levels and counts toward recovery."""
        c = self.config
        self.level = (
            residual
            if not np.isfinite(self.level)
            else (1 - c.level_rate) * self.level + c.level_rate * residual
        )
        self.inlier_level = (
            inlier_fraction
            if not np.isfinite(self.inlier_level)
            else (1 - c.level_rate) * self.inlier_level + c.level_rate * inlier_fraction
        )
        self.good_run += 1
        if not self.ok and self.good_run >= c.recover_frames:
            self.ok = True
            self.reason = ""
