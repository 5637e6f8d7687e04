"""`NerfSlam`: NSUpdate (tracking + online mapping) on the NeRF map as a Drake LeafSystem.

Every tick's "estimate" phase (see `timing`), the system predicts the robot's state with the
plant model and the command applied over the last period (the motion model), tracks the
camera against the map from the current RGB-D frame starting at that guess, and stores the
tracked state as its discrete state. The safety filter reads that estimate; ground truth is
only used to score it.

Threading and timing model (the control loop never waits for mapping):
  * Tracking runs inline in the discrete update (Gauss-Newton on ~800 pixels, no rendering),
    so the estimate is ready at +0 ms and the filter uses it at +1 ms.
  * `mapping="thread"` (the default): the update only decides. Keyframes (every few frames or
    after enough motion, the rig's beside the tracked camera's) and window moves are handed
    to the mapping thread (`slam.handoff`: a queue, never a lock), which inserts and fuses
    them, refines the map and commits a new snapshot; its priority is lowered
    (`thread_budget`). `mapping="inline"`: all of that within the update, deterministic;
    `mapping="off"`: none.
  * Tracking and the predictor read only committed snapshots (`NerfMap.commit`: the grid
    copied, swapped in under a lock held for the swap alone), never the grid being trained.
  * The `timing` output times each update's parts (`timing.SLAM_TIMING_NAMES`: image reads,
    tracking and health, the hand-off); with the filter's, the step logger adds them up into
    the whole loop's (`timing.loop_timing`).
  * The heavy torch state (grids, optimiser, keyframes) lives in the `NerfSlamCore` member,
    not in Drake's state, which Drake copies on every event; only the small estimate is state.

Late and dropped frames (`frame_time` connected): a frame showing tick j is tracked at tick
j's time: the motion model runs from the last tracked frame's estimate (tick i) through the
commands applied over ticks i..j-1, and the tracked estimate is then propagated to the current
tick k with the commands of ticks j..k-1 (all applied commands are kept since the last
tracked frame). Each frame is tracked once: a tick without a new frame (dropped, or the same
late frame again) is dead reckoning (the motion model from the previous estimate), the health
monitor is not updated and its row's frame entries are NaN. Keyframes and the staleness check
use the frame's own pose. Without this the tracker aligned an old image at the current pose's
guess: at 100 ms latency the estimate lagged one tick (10.5 cm tracking error measured), and
keyframes were fused at the wrong pose.

The estimate starts at the configured start state: the pretrained map fixes the world frame,
and the robot is told where it starts in it (as a SLAM system is initialised).

Ports:
  input  `color_image`       ImageRgba8U from the robot's camera;
  input  `depth_image`       ImageDepth32F from the same camera;
  input  `applied_command`   the command applied over the last period (the filter's output);
  input  `frame_time`        optional [t]: the tick time of the pose the depth frame shows
                             (`depth_noise.DepthSensorModel`'s output of that name); late or
                             dropped frames are then tracked at their own time (below).
                             Unconnected: every frame shows the current tick;
  input  `color_image_<name>`, `depth_image_<name>`  each further camera of a rig (`rig_mounts`):
                             mapped, not tracked; each keyframe of the tracked camera adds
                             theirs at the tracked pose times their mount, so the online map
                             learns what the rear and side cameras see (with optional
                             `frame_time_<name>`: only when it shows the tracked frame's tick);
  output `state_estimate`    the plant state estimate [x, y, z, yaw(, vx, vy)] at the
                             current tick;
  output `frame_state_estimate`  the estimate at the tick the last tracked depth frame shows
                             (= `state_estimate` without latency): where the filter's current
                             image was taken (`safety.filter.CbfFilter`'s `frame_state`);
  output `tracking_ok`       [1.0] while tracking is healthy, [0.0] while not
                             (`slam.health.TrackingHealthMonitor`, with hysteresis);
  output `tracking_health`   vector named by `slam.health.SLAM_HEALTH_NAMES` (the
                             monitor's tests and the map staleness of this frame);
  output `timing`            the update's wall-clock parts, ms (`timing.SLAM_TIMING_NAMES`).

Tracking health: each frame is judged (blank frame, inlier fraction, residual against its
running level, tracked pose against the motion model). A frame whose inlier fraction falls
well below its running level is relocalised (`slam.relocalise`: a grid of poses around the
tracked one, then Gauss-Newton); a clearly better pose elsewhere replaces the tracked one and
fails the frame ("tracking diverged", `slam.health.TrackingHealthMonitor`). A blank frame
is not tracked (the estimate is the motion model's) and no unhealthy frame becomes a
keyframe, so a blinded camera or a wrong pose never writes into the map. A sparse view (some
returns, too few to verify the pose: open sky) is not tracked either, and is unverified (dead
reckoning within its limits). The odometry (the applied commands integrated through the
model from the initial state, never corrected) bounds slow drift: a frame whose tracked motion
over the last `TrackingHealthConfig.odometry_window` seconds differs from the odometry's
beyond its bound fails, and its estimate takes the odometry's motion over that window; a
tracked jump counts only where the view supports it (`_jump_supported`). The safety filter
reads `tracking_ok` and brakes while it is 0.

Staleness: on a healthy frame the map is rendered at the estimated pose and compared with the
depth image (`slam.health.stale_pixels`: beyond max(3 cm, 3 sigma(z))); the stale pixels
are the disagreement's regions (`slam.health.stale_region`: no edge seams, components of
at least `StalenessConfig.min_pixels` pixels). A stale frame is logged when staleness starts
and becomes the next keyframe at once, so online mapping fuses and refines on the changed part
of the world first; while the map stays stale, a further frame is forced only when its stale
region grew (`StalenessConfig.regrow`: something new came into view), so a view that mapping
cannot explain does not make every frame a keyframe.

Online margin (`slam.online_margin`): on each healthy frame the map's min depth at the tracked
pose (the staleness render) is compared with the frame's (over its pixels with a return, less
those of its stale region seen in the map's free space: a new object is the world's change,
not the map's error); the rolling bound of those live scores can only raise the margin in
effect above the checkpoint's (`NerfMap.live_margin`, read by the predictor at once). A rise of 1
cm or more over the
largest so far is logged; `tracking_health` carries the margin and the frame's score.

The map is not a port: the predictor and the baselines' density hold the same `NerfMap` object
as `core.map` and read its committed snapshots (`NerfMap.commit`, `version`).
"""

import logging
import time
from dataclasses import dataclass
from dataclasses import field as dc_field
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, Context, LeafSystem
from pydrake.systems.sensors import ImageDepth32F, ImageRgba8U
from scipy import ndimage

from nerfcbf_drake.errors import UserError
from nerfcbf_drake.nerf.calibration import DEFAULT_CONFIDENCE, DEFAULT_DELTA
from nerfcbf_drake.nerf.map import CALIBRATION_KEY
from nerfcbf_drake.robots.dynamics import PlanarModel
from nerfcbf_drake.robots.plants import BODY_RADIUS
from nerfcbf_drake.safety.filter import depth_image_to_array
from nerfcbf_drake.sensing.camera import R_BC, PinholeCameraConfig, planar_poses_to_X_WC
from nerfcbf_drake.slam.core import NerfSlamCore
from nerfcbf_drake.slam.handoff import MappingWorker
from nerfcbf_drake.slam.health import (
    RELOCALISE_CODES,
    SLAM_HEALTH_NAMES,
    StalenessConfig,
    TrackingHealthConfig,
    TrackingHealthMonitor,
    apply_planar_motion,
    blank_frame,
    planar_motion_disagreement,
    stale_pixels,
    stale_region,
)
from nerfcbf_drake.slam.modes import MAPPING_MODES
from nerfcbf_drake.slam.online_margin import OnlineMargin, OnlineMarginConfig, live_score
from nerfcbf_drake.slam.relocalise import RelocalisationConfig, relocalise
from nerfcbf_drake.timing import CONTROL_PERIOD_S, ESTIMATE_OFFSET_S, SLAM_TIMING_NAMES

LOGGER = logging.getLogger(__name__)
# A start the map knows nothing of (`NerfSlam._bootstrap_unmapped_start`): how far around it
# the space no level camera sees, steeply above and below, counts as free (m; its rendered
# stand-in surface then lies at least this far off, 10 d_c), and how much shallower than the
# cameras' covered elevation that space begins (rad; a voxel's slack at the frustum edge).
BOOTSTRAP_FREE_RADIUS = 1.0
BOOTSTRAP_ELEVATION_MARGIN = np.radians(3.0)


def covered_elevation(camera_config: PinholeCameraConfig) -> float:
    """The elevation (rad) up to which a level pinhole camera sees at every azimuth of its
    image: the half-height angle shrinks towards the image's sides, to
    atan(tan(half-height) cos(half-width)) at its corners (30.5 degrees for the 120 x 100
    ring4-tall cameras, whose centre column reaches 39.8)."""
    c = camera_config
    half_width = np.arctan(0.5 * c.width / c.fx)
    return float(np.arctan(0.5 * c.height / c.fy * np.cos(half_width)))


def planar_pose_from_X_WC(X_WC: np.ndarray) -> np.ndarray:
    """(4, 4) camera pose -> (x, y, z, yaw) of the body (camera at the body origin)."""
    R_WB = np.asarray(X_WC)[:3, :3] @ R_BC.matrix().T
    return np.array([X_WC[0, 3], X_WC[1, 3], X_WC[2, 3], np.arctan2(R_WB[1, 0], R_WB[0, 0])])


@dataclass
class _Frame:
    """One tracked frame as `NerfSlam._update` judges it: what each phase found (the working
    state of one NSUpdate, passed from phase to phase)."""

    tick: int  # The current tick.
    frame_tick: int  # The tick the frame shows.
    guess: np.ndarray  # The motion model's state at the frame's tick.
    X_guess: np.ndarray  # ...as a camera pose.
    color: np.ndarray  # The tracked camera's images.
    depth: np.ndarray
    blank: bool  # Nothing to align (`slam.health.blank_frame`)...
    sparse: bool  # ...or too few returns to verify a pose.
    valid_fraction: float
    odometry: tuple  # `NerfSlam._advance_odometry` at the frame's tick.
    dead_reckoning: tuple  # (m, rad) of the guess from the last verified pose.
    view_depth: np.ndarray  # The tracking view's depth (this camera's, or a rig camera's).
    X_WC: np.ndarray  # The estimate as judged so far (the motion model's until tracked).
    view_color: Optional[np.ndarray] = None  # A rig camera's colour when it is the view.
    X_mount: Optional[np.ndarray] = None  # The tracking view's camera in this one's frame.
    n_returns: float = 0.0
    rendered: Optional[np.ndarray] = None  # The map's depth at the estimate.
    stale_mask: Optional[np.ndarray] = None
    new_object: Optional[np.ndarray] = None
    unexplored: Optional[np.ndarray] = None
    explored: Optional[np.ndarray] = None  # Which sampled points lie in explored space.
    unverified: bool = False
    verdict: str = ""  # Relocalisation's (`RELOCALISE_CODES`).
    divergence: str = ""
    relocalised_distance: float = np.nan
    fit: dict = dc_field(default_factory=dict)
    motion: float = np.nan
    yaw_error: float = np.nan
    jumped: bool = False
    odometry_error: Optional[tuple] = None
    ok: bool = True
    n_stale: float = np.nan
    score: float = np.nan

    @property
    def untracked(self) -> bool:
        return self.blank or self.sparse

    def view(self, X: np.ndarray) -> np.ndarray:
        """A pose of this camera -> the tracking view's camera."""
        return X if self.X_mount is None else X @ self.X_mount

    def unview(self, X: np.ndarray) -> np.ndarray:
        """...and back."""
        return X if self.X_mount is None else X @ np.linalg.inv(self.X_mount)


class NerfSlam(LeafSystem):
    """Tracks the robot against the NeRF map and keeps the map up to date.

    Args:
        model: the plant's `dynamics.PlanarModel` (the motion model).
        core: a `nerf.NerfSlamCore` on the shared map.
        initial_state: the state estimate before the first frame.
        mapping: "thread", "inline" or "off" (see the module docstring).
        health: a `slam.health.TrackingHealthConfig` (default thresholds if None).
        staleness: a `slam.health.StalenessConfig`.
        depth_sigma: the depth sensor's axial noise sigma(z) (m) for the staleness threshold,
            e.g. `depth_noise.DepthNoise.sigma`; None: a perfect sensor (the 3 cm floor).
        relocalisation: a `slam.relocalise.RelocalisationConfig` (the search around a
            suspicious frame's tracked pose).
        online_margin: a `slam.online_margin.OnlineMarginConfig` (the live margin refresh).
    """

    def __init__(
        self,
        model: PlanarModel,
        core: NerfSlamCore,
        initial_state: np.ndarray,
        mapping: str = "thread",
        period: float = CONTROL_PERIOD_S,
        offset: float = ESTIMATE_OFFSET_S,
        rig_mounts: Optional[Sequence[Tuple[str, np.ndarray]]] = None,
        health: Optional[TrackingHealthConfig] = None,
        staleness: Optional[StalenessConfig] = None,
        depth_sigma: Optional[Callable[[np.ndarray], np.ndarray]] = None,
        relocalisation: Optional[RelocalisationConfig] = None,
        online_margin: Optional[OnlineMarginConfig] = None,
    ) -> None:
        super().__init__()
        if mapping not in MAPPING_MODES:
            raise UserError(
                f"unknown mapping mode '{mapping}'; choose one of {list(MAPPING_MODES)}"
            )
        self.set_name("nerf_slam")
        self.model = model
        self.core = core
        self.period = period
        self.mapping = mapping
        self._offset = offset
        x0 = np.asarray(initial_state, dtype=np.float64)
        if x0.shape != (model.state_size,):
            raise ValueError(f"initial state must have {model.state_size} entries, got {x0.shape}")
        self._declare_ports(x0, rig_mounts)
        self._init_health(health, staleness, depth_sigma, relocalisation, online_margin)
        # Late frames: (tick, estimate) of the last tracked frame, the commands applied since
        # (tick -> command over [tick, tick + 1]); plain Python state like the monitor's.
        self._anchor = (0, x0.copy())
        self._tracked_tick = -1
        self._commands: Dict[int, np.ndarray] = {}
        # The pose of the last frame that verified its estimate (the start: given).
        self._verified_X = planar_poses_to_X_WC(x0[None, :4])[0]
        self._reset_odometry(x0)
        self.update_ms: List[float] = []  # Each NSUpdate's wall-clock time, images read.
        self._sensing_s = self._handoff_s = 0.0  # This tick's image reads and hand-off.
        # The mapping thread (`mapping="thread"`), started at the first keyframe.
        self.worker = MappingWorker(core) if mapping == "thread" else None
        self.bootstrapped = False  # Whether the map started from the first frame (unmapped).
        # The rig camera tracked in place of this one while it sees too little (None: this
        # one; `_tracking_view`).
        self.tracking_camera: Optional[str] = None
        self._bootstrap_open = True  # Until the first trackable frame.

    def _declare_ports(self, x0, rig_mounts):
        """The ports and discrete state (module docstring)."""
        model = self.model
        self.DeclareAbstractInputPort("color_image", AbstractValue.Make(ImageRgba8U()))
        self.DeclareAbstractInputPort("depth_image", AbstractValue.Make(ImageDepth32F()))
        self.DeclareVectorInputPort("applied_command", model.command_size)
        self._frame_time_port = self.DeclareVectorInputPort("frame_time", 1)
        # Further rig cameras: (name, X_C0Ck) their pose in the tracked camera's frame. They
        # are mapped, not tracked: each keyframe of the tracked camera adds theirs.
        self.rig_mounts = [
            (name, np.asarray(X, dtype=np.float64)) for name, X in (rig_mounts or [])
        ]
        self._rig_ports = [
            (
                self.DeclareAbstractInputPort(
                    f"color_image_{name}", AbstractValue.Make(ImageRgba8U())
                ),
                self.DeclareAbstractInputPort(
                    f"depth_image_{name}", AbstractValue.Make(ImageDepth32F())
                ),
                X,
                self.DeclareVectorInputPort(f"frame_time_{name}", 1),
            )
            for name, X in self.rig_mounts
        ]
        self._estimate_index = self.DeclareDiscreteState(BasicVector(x0))
        self.DeclarePeriodicDiscreteUpdateEvent(self.period, self._offset, self._update)
        self.DeclareStateOutputPort("state_estimate", self._estimate_index)
        self._frame_state_index = self.DeclareDiscreteState(BasicVector(x0))
        self.DeclareStateOutputPort("frame_state_estimate", self._frame_state_index)
        self._ok_index = self.DeclareDiscreteState(BasicVector([1.0]))
        health0 = np.full(len(SLAM_HEALTH_NAMES), np.nan)
        health0[:2] = 1.0
        self._health_index = self.DeclareDiscreteState(BasicVector(health0))
        self.DeclareStateOutputPort("tracking_ok", self._ok_index)
        self.DeclareStateOutputPort("tracking_health", self._health_index)
        self._timing_index = self.DeclareDiscreteState(len(SLAM_TIMING_NAMES))
        self.DeclareStateOutputPort("timing", self._timing_index)

    def _init_health(
        self,
        health: Optional[TrackingHealthConfig],
        staleness: Optional[StalenessConfig],
        depth_sigma: Optional[Callable[[np.ndarray], np.ndarray]],
        relocalisation: Optional[RelocalisationConfig],
        online_margin: Optional[OnlineMarginConfig],
    ) -> None:
        """The health monitor, staleness, relocalisation and online-margin state."""
        self.health = TrackingHealthMonitor(health)
        self.staleness = staleness or StalenessConfig()
        self.depth_sigma = depth_sigma
        self.relocalisation = relocalisation or RelocalisationConfig()
        self.relocalisation.validate()
        calibration = self.core.map.metadata.get(CALIBRATION_KEY, {})
        self.margin = OnlineMargin(
            self.core.map.calibrated_margin,
            online_margin,
            delta=calibration.get("delta", DEFAULT_DELTA),
            confidence=calibration.get("confidence", DEFAULT_CONFIDENCE),
        )
        self._margin_logged = self.margin.max_margin
        self._stale = False  # Whether the last judged frame was stale (logs the start).
        # Smallest stale region (pixels) since the last keyframe forced by staleness; None:
        # none forced in this stale spell.
        self._stale_reference: Optional[int] = None
        self.last_stale_mask: Optional[np.ndarray] = None  # The last checked frame's, (h, w).
        self.health_rows: List[np.ndarray] = []  # SLAM_HEALTH_NAMES per update.

    def set_initial_estimate(self, context: Context, state: np.ndarray) -> None:
        """Starts the estimate (and the frame state, the odometry) at `state` in `context`."""
        state = np.asarray(state, dtype=np.float64)
        # pydrake's stub types the value as ndarray[float64] (a dtype in the shape's place).
        context.SetDiscreteState(self._estimate_index, state)  # type: ignore[arg-type]
        context.SetDiscreteState(self._frame_state_index, state)  # type: ignore[arg-type]
        self._anchor = (0, state.copy())
        self._tracked_tick = -1
        self._commands = {}
        self._verified_X = planar_poses_to_X_WC(state[None, :4])[0]
        self._bootstrap_open = True
        self._reset_odometry(state)

    def _reset_odometry(self, state):
        """The odometry starts at the given state (tick 0); the window at the first frame
        (the initial state is a guess the first frame may correct)."""
        self._odometry = (0, np.array(state, dtype=np.float64))
        self._odometry_driven = (0.0, 0.0)  # Distance (m) and angle (rad) driven so far.
        # (frame tick, estimate x y z yaw, odometry x y z yaw, distance, angle driven so far).
        self._odometry_window = []
        self._odometry_drifted = False  # The last frame failed the odometry test.

    def _advance_odometry(self, frame_tick):
        """The odometry's (x, y, z, yaw), distance and angle driven at `frame_tick`."""
        odo_tick, last = self._odometry
        distance, turned = self._odometry_driven
        x = last
        if frame_tick > odo_tick:
            x = self._propagate(last, odo_tick, frame_tick)
            self._odometry = (frame_tick, x)
        distance += float(np.hypot(*(x[:2] - last[:2])))
        turned += abs(float(np.angle(np.exp(1j * (x[3] - last[3])))))
        self._odometry_driven = (distance, turned)
        return x[:4].copy(), distance, turned

    def _odometry_test(self, frame_tick, pose, odometry):
        """(translation, yaw, distance, angle, window s) of `planar_motion_disagreement`
        between the frame's pose and the odometry since the window's oldest frame, and that
        frame; (None, None) when the test is off or the window holds no earlier frame."""
        window = self.health.config.odometry_window
        first = frame_tick - int(round(window / self.period))
        old = next((entry for entry in self._odometry_window if entry[0] >= first), None)
        if window <= 0 or old is None or old[0] >= frame_tick:
            return None, None
        odo_now, distance, turned = odometry
        translation, yaw = planar_motion_disagreement(old[1], pose, old[2], odo_now)
        return (
            translation,
            yaw,
            distance - old[3],
            turned - old[4],
            (frame_tick - old[0]) * self.period,
        ), old

    def _propagate(self, x, from_tick, to_tick):
        """x at `from_tick` advanced with the applied commands of ticks from_tick..to_tick-1."""
        for i in range(from_tick, to_tick):
            u = self._commands.get(i)
            x = self.model.step(
                x, np.zeros(self.model.command_size) if u is None else u, self.period
            )[0]
        return x

    @staticmethod
    def _port_tick(port, context, period):
        """The tick a `frame_time` port names (None: unconnected; -1: no frame yet)."""
        if not port.HasValue(context):
            return None
        t = float(port.Eval(context)[0])
        return int(round(t / period)) if np.isfinite(t) else -1

    def stop(self) -> None:
        """Stops the mapping thread (`MappingWorker.stop`: waits for its current step, then
        inserts the keyframes still queued)."""
        if self.worker is not None:
            self.worker.stop()

    def _stale_view_is_new(self, n_stale):
        """Whether a stale frame's region is news to mapping (see the module docstring):
        the first of a stale spell, or grown by `regrow` over the smallest region since the
        last forced keyframe. Records the forced one."""
        reference = self._stale_reference if self._stale_reference is not None else 0
        if self._stale_reference is not None:
            reference = min(reference, n_stale)
        new = self._stale_reference is None or (
            n_stale >= self.staleness.regrow * reference
            and n_stale - reference >= self.staleness.min_pixels
        )
        self._stale_reference = n_stale if new else reference
        return new

    def _read_depth(self, port, context):
        """A depth port's image (h, w) float32, its read timed as sensing."""
        return self._timed_read(lambda: depth_image_to_array(port.Eval(context)))

    def _read_color(self, port, context):
        """A colour port's image (h, w, 3) uint8, its read timed as sensing."""
        return self._timed_read(lambda: np.array(port.Eval(context).data, copy=True)[:, :, :3])

    def _timed_read(self, read):
        """`read()`, its wall-clock time added to this tick's sensing (Drake renders a
        camera's image when it is first read in a tick)."""
        start = time.perf_counter()
        image = read()
        self._sensing_s += time.perf_counter() - start
        return image

    def _update(self, context, discrete_state):
        start = time.perf_counter()
        self._sensing_s = self._handoff_s = 0.0
        x_prev = context.get_discrete_state(self._estimate_index).get_value().copy()
        tick = int(round((context.get_time() - self._offset) / self.period))
        first_tick = context.get_time() < self._offset + 0.5 * self.period
        if not first_tick:  # The command applied over the last period moved tick-1 -> tick.
            self._commands[tick - 1] = np.array(self.get_input_port(2).Eval(context), np.float64)
        frame_tick = self._port_tick(self._frame_time_port, context, self.period)
        if frame_tick is None:  # Every frame shows this tick: the motion model from x_prev.
            frame_tick, base_tick, base = tick, (tick if first_tick else tick - 1), x_prev
        elif frame_tick <= self._tracked_tick or frame_tick < 0 or frame_tick > tick:
            self._dead_reckoning(context, discrete_state, x_prev, tick, first_tick)
            self._store_timing(discrete_state, start)
            return
        else:
            base_tick, base = self._anchor
        f = self._read_frame(
            context, tick, frame_tick, self._propagate(base, base_tick, frame_tick)
        )
        work_start = time.perf_counter()
        self._track_frame(context, f)
        self._judge_view(f)
        if self._should_relocalise(f):
            self._relocalise(f)
        if f.verdict in ("", "confirmed") and not f.unverified and f.new_object is not None:
            # A pose that relocalisation confirmed (or that was never in doubt) is judged on
            # the points the map should explain; a jump is relocalised first, on the raw fit.
            self._judge_sample(f.view(f.X_WC), f.unexplored, f.new_object)
        self._judge_health(f, context.get_time())
        self._judge_staleness(f, context.get_time())
        self._map_frame(context, f)
        self.update_ms.append(1e3 * (time.perf_counter() - work_start - self._sensing_s))
        self._publish(discrete_state, f)
        self._store_timing(discrete_state, start)

    def _store_timing(self, discrete_state, start):
        """This tick's `SLAM_TIMING_NAMES` from its start (`perf_counter`) on."""
        total = time.perf_counter() - start
        tracking = total - self._sensing_s - self._handoff_s
        discrete_state.set_value(
            self._timing_index,
            1e3 * np.array([self._sensing_s, tracking, self._handoff_s, total]),
        )

    def _read_frame(self, context, tick, frame_tick, guess) -> _Frame:
        """The frame's images, what they hold, the odometry and the motion model's pose
        (`guess`, the state at the frame's tick) against the last verified one."""
        color = self._read_color(self.get_input_port(0), context)
        depth = self._read_depth(self.get_input_port(1), context)
        X_guess = planar_poses_to_X_WC(guess[None, :4])[0]
        c = self.health.config
        blank, valid_fraction = blank_frame(color, depth, c.blank_valid_fraction)
        # The motion model's pose against the last verified frame's (the start until one is).
        reckoned = X_guess[:3, 3] - self._verified_X[:3, 3]
        verified_yaw = planar_pose_from_X_WC(self._verified_X)[3]
        return _Frame(
            tick=tick,
            frame_tick=frame_tick,
            guess=guess,
            X_guess=X_guess,
            color=color,
            depth=depth,
            blank=blank,
            # Some returns, too few to verify the pose (open sky): not tracked, unverified.
            sparse=not blank and valid_fraction < c.min_valid_fraction,
            valid_fraction=valid_fraction,
            odometry=self._advance_odometry(frame_tick),
            view_depth=depth,
            X_WC=X_guess,
            dead_reckoning=(
                float(np.linalg.norm(reckoned[:2])),
                abs(float(np.angle(np.exp(1j * (guess[3] - verified_yaw))))),
            ),
        )

    def _track_frame(self, context, f: _Frame):
        """Bootstraps an unmapped start at the first trackable frame, picks the tracking view
        and tracks it from the motion model's pose (`f.X_WC`)."""
        if self._bootstrap_open and not f.untracked and self.mapping != "off":
            # The first frame that can be tracked (a blank or sparse one before it, a sensor
            # starting up, does not count; neither verifies a pose, so dead reckoning still
            # counts from the start), while the robot is still where it was told it starts:
            # the start pose is what a bootstrap trusts.
            self._bootstrap_open = False
            c = self.health.config
            if (
                f.dead_reckoning[0] <= c.dead_reckoning_translation
                and f.dead_reckoning[1] <= c.dead_reckoning_yaw
            ):
                self._bootstrap_unmapped_start(context, f.color, f.depth, f.X_guess, f.frame_tick)
        # The tracked camera sees too little to align (open sky, the edge of the world, a
        # failed sensor): the rig camera with the most returns at this tick is tracked
        # instead (`_tracking_view`), and everything judged on the view below is judged on
        # that camera's image at its pose. Mapping still takes this camera's frame.
        view_name = None
        if f.untracked and self._rig_ports:
            other = self._tracking_view(context, f.frame_tick)
            if other is not None:
                view_name, f.view_color, f.view_depth, f.X_mount, f.valid_fraction = other
                f.blank = f.sparse = False
        self._log_tracking_view(view_name, context.get_time())
        if f.untracked:  # Nothing to align: the motion model carries the estimate.
            self.core.last_fit = {"points": 0, "inlier_fraction": 0.0, "residual": np.nan}
        elif f.X_mount is None:
            f.X_WC = self.core.track(f.color, f.depth, f.X_guess)
        else:
            assert f.view_color is not None  # `_tracking_view` sets both.
            f.X_WC = f.unview(self.core.track(f.view_color, f.view_depth, f.view(f.X_guess)))
        f.n_returns = f.valid_fraction * f.view_depth.size

    def _judge_view(self, f: _Frame):
        """The map at the tracked pose: staleness, the new object, what reaches unexplored
        space, and whether the view verifies the pose at all (`f.unverified`)."""
        if not f.untracked and self.staleness.enabled:
            # The map at the tracked pose: staleness, the margin's score and, first, the
            # points that a new object explains (tracking_health: "new objects").
            f.rendered, f.stale_mask, f.new_object = self._staleness(f.view_depth, f.view(f.X_WC))
        if not f.untracked and self.core.map.has_observed:
            # What reaches space the map never observed is judged by nothing (exploration).
            if f.rendered is None:
                f.rendered = self._render(f.view(f.X_WC))
            f.unexplored = self.core.unexplored_pixels(f.view_depth, f.rendered, f.view(f.X_WC))
        f.explored = None if f.sparse else self._judge_sample(f.view(f.X_WC), f.unexplored)
        f.unverified = bool(
            f.sparse
            or (
                not f.blank
                and f.explored is not None
                and f.explored.mean() < self.health.config.min_mapped_points
            )
        )

    def _render(self, X_WC):
        """The committed map's depth image at camera pose `X_WC`."""
        return self.core.map.render_depth(X_WC[None], self.core.camera_config)[0]

    def _should_relocalise(self, f: _Frame) -> bool:
        """Whether the frame's inlier fraction fell enough below its level to search."""
        return (
            not f.blank
            and not f.unverified
            and self.relocalisation.enabled
            and self.core.last_points is not None
            and self.health.suspicious(self.core.last_fit["inlier_fraction"])
        )

    def _relocalise(self, f: _Frame):
        """Searches around the tracked pose (`nerf.relocalise`); a clearly better pose whose
        map agrees with the view is adopted (verdict "diverged"), none is "lost"."""
        X_R, fit_R = relocalise(
            self.core, self._explored_points(f.explored), f.view(f.X_WC), self.relocalisation
        )
        X_R = f.unview(X_R)
        f.relocalised_distance = float(np.linalg.norm(X_R[:3, 3] - f.X_WC[:3, 3]))
        yaw_R = abs(
            np.angle(
                np.exp(1j * (planar_pose_from_X_WC(X_R)[3] - planar_pose_from_X_WC(f.X_WC)[3]))
            )
        )
        f.verdict, f.divergence = self.health.relocalisation_verdict(
            self.core.last_fit["inlier_fraction"],
            fit_R["inlier_fraction"],
            f.relocalised_distance,
            yaw_R,
        )
        staleness_R = None
        if f.verdict == "diverged" and f.stale_mask is not None:
            # The relocalised pose must also make the map agree with the view better: on
            # a view filled by something new (a box face) the search fits its points to
            # some mapped wall elsewhere, where the map's render disagrees with the image.
            staleness_R = self._staleness(f.view_depth, f.view(X_R))
            n_R, n_T = int(staleness_R[1].sum()), int(f.stale_mask.sum())
            if n_R > n_T or n_R > self.health.config.adopt_max_stale_fraction * f.n_returns:
                f.verdict = "lost"
                f.divergence = (
                    f"tracking lost: a pose {100 * f.relocalised_distance:.1f} cm "
                    f"away explains the points, but the map there disagrees "
                    f"with {100 * n_R / max(f.n_returns, 1):.0f} % of the view"
                )
        if f.verdict == "diverged":  # The relocalised pose explains clearly more: adopted.
            f.X_WC = X_R
            self.core.last_fit = fit_R
            if staleness_R is not None:  # Judged at the adopted pose.
                f.rendered, f.stale_mask, f.new_object = staleness_R
                if f.unexplored is not None:
                    f.unexplored = self.core.unexplored_pixels(
                        f.view_depth, f.rendered, f.view(f.X_WC)
                    )
        # "lost": nothing explains the view (a new object fills it, or a kidnap beyond the
        # search); the tracked pose stays (a lost search's best pose is no estimate) and
        # the frame fails.

    def _judge_motion(self, f: _Frame):
        """The tracked motion against the motion model's (`f.motion`, `f.yaw_error`,
        `f.jumped`) and the odometry's (`f.odometry_error`). Returns (whether the jump is one
        the view does not support, the odometry window's first entry)."""
        c = self.health.config
        f.motion = float(np.linalg.norm(f.X_WC[:3, 3] - f.X_guess[:3, 3]))
        f.yaw_error = abs(np.angle(np.exp(1j * (planar_pose_from_X_WC(f.X_WC)[3] - f.guess[3]))))
        # Slow drift (odometry agreement); a jump the motion test sees, or a relocalised
        # pose, is the tracker's correction: the window starts again there -- unless the map
        # explains the view at the motion model's pose about as well (`_jump_supported`: a
        # slide along a direction the view barely constrains, not a kidnap), or right after
        # a drift (the tracker pulling back to its drifted pose), which the window judges.
        jump = not (f.motion <= c.motion_translation and f.yaw_error <= c.motion_yaw)
        unsupported = (
            jump
            and f.verdict != "diverged"
            and not (f.blank or f.unverified)
            and not self._jump_supported(f.explored, f.view(f.X_WC), f.view(f.X_guess))
        )
        f.jumped = f.verdict == "diverged" or (
            jump and not unsupported and not self._odometry_drifted
        )
        judged = f.X_guess if unsupported else f.X_WC
        f.odometry_error, window_start = (
            (None, None)
            if (f.blank or f.unverified or f.jumped)
            else self._odometry_test(f.frame_tick, planar_pose_from_X_WC(judged), f.odometry)
        )
        return unsupported, window_start

    def _judge_health(self, f: _Frame, time_s: float):
        """The health monitor's verdict on the frame (`f.ok`), and the estimate it leaves:
        the odometry's after a drift, the motion model's after a failed alignment."""
        f.fit = self.core.last_fit
        unsupported, window_start = self._judge_motion(f)
        judged_stale = (
            f.stale_mask
            if f.unexplored is None or f.stale_mask is None
            else f.stale_mask & ~f.unexplored
        )
        stale_fraction = (
            float(judged_stale.sum()) / f.n_returns
            if judged_stale is not None and f.n_returns > 0
            else 0.0
        )
        was_ok = self.health.ok
        f.ok = self.health.update(
            f.valid_fraction,
            f.blank,
            f.fit["inlier_fraction"],
            f.fit["residual"],
            f.motion,
            f.yaw_error,
            f.divergence,
            stale_fraction,
            f.unverified,
            f.dead_reckoning,
            unverified_why=(
                f"{100 * f.valid_fraction:.1f} % depth returns"
                if f.sparse
                else "it reaches beyond the mapped space"
            ),
            odometry=f.odometry_error,
        )
        self._odometry_drifted = self.health.drifted
        if self.health.drifted:
            # The tracker slid away from the odometry: the window's odometry motion from its
            # first frame's estimate is the estimate (drift bounded by the odometry's).
            x, y, yaw = apply_planar_motion(window_start[1], window_start[2], f.odometry[0])
            f.X_WC = planar_poses_to_X_WC(np.array([[x, y, f.guess[2], yaw]]))[0]
        elif (
            self.health.fit_failed or f.verdict == "lost" or f.unverified or unsupported
        ) and not f.blank:
            # A failed alignment is no measurement: the motion model carries the estimate
            # (a box face filling the view let Gauss-Newton slide 0.5 m while flagged); an
            # unverified view's few mapped points are none either, nor is a jump the view
            # does not support.
            f.X_WC = f.X_guess
        if self.health.frame_ok and not f.unverified and not f.blank:
            self._verified_X = f.X_WC.copy()  # Dead reckoning counts from here.
        if was_ok and not f.ok:
            LOGGER.warning(
                "t=%.2f s: tracking unhealthy (%s); the filter brakes until %d good frames",
                time_s,
                self.health.reason,
                self.health.config.recover_frames,
            )
        elif f.ok and not was_ok:
            LOGGER.warning("t=%.2f s: tracking healthy again", time_s)

    def _judge_staleness(self, f: _Frame, time_s: float):
        """On a healthy frame: the stale region (forcing a keyframe when it is news) and the
        live score that refreshes the map's online margin."""
        # The live margin scores the map at a verified pose only.
        refresh = self.health.frame_ok and not f.unverified and self.margin.config.enabled
        if self.health.frame_ok and f.stale_mask is not None:
            self.last_stale_mask = f.stale_mask
            f.n_stale = int(f.stale_mask.sum())
            stale = f.n_stale >= max(self.staleness.min_pixels, 1)
            if stale and not self._stale:
                LOGGER.warning(
                    "t=%.2f s: the map is stale: a region of %d pixels disagrees "
                    "with the depth image beyond the noise; mapping takes this "
                    "frame first",
                    time_s,
                    f.n_stale,
                )
            self._stale = stale
            if not stale:
                self._stale_reference = None  # The spell ended: the next one is news.
            self.core.force_keyframe = stale and self._stale_view_is_new(f.n_stale)
        if refresh:
            if f.rendered is None:
                f.rendered = self._render(f.view(f.X_WC))
            # A new object is the world's change, not the map's error (online_margin).
            ignore = f.new_object if self.margin.config.skip_new_objects else None
            f.score = live_score(
                f.rendered, f.view_depth, self.core.camera_config.depth_max, ignore
            )
            self.core.map.live_margin = self.margin.update(f.score)
            if self.margin.margin >= self._margin_logged + 0.01:
                LOGGER.warning(
                    "t=%.2f s: the map's margin rises to %.1f cm (checkpoint %.1f "
                    "cm): a live view's min depth was %.1f cm nearer than the map's",
                    time_s,
                    100 * self.margin.margin,
                    100 * self.margin.checkpoint_margin,
                    100 * f.score,
                )
                self._margin_logged = self.margin.margin

    def _map_frame(self, context, f: _Frame):
        """A healthy frame goes to mapping: inline, keyframes are added and refined here;
        with the mapping thread, they (and window moves) are handed off and the thread is
        woken, never waited for. Timed as the tick's hand-off."""
        if self.mapping == "off" or not self.health.frame_ok:
            return
        start, sensed = time.perf_counter(), self._sensing_s
        inline = self.mapping == "inline"
        if self.core.after_tracking(f.color, f.depth, f.X_WC, map_inline=inline):
            self._add_rig_keyframes(context, f.frame_tick, f.X_WC, hand_off=not inline)
        if self.worker is not None and len(self.core.inbox):
            self.worker.wake()
        self._handoff_s += time.perf_counter() - start - (self._sensing_s - sensed)

    def _publish(self, discrete_state, f: _Frame):
        """The estimate at the frame's tick, propagated to this tick, and the health row."""
        x_frame = f.guess.copy()
        # The tracker measures the pose; the double integrator's velocity follows the model.
        x_frame[:4] = planar_pose_from_X_WC(f.X_WC)
        self._anchor, self._tracked_tick = (f.frame_tick, x_frame.copy()), f.frame_tick
        if f.jumped and not f.blank:
            self._odometry_window = []
        first = f.frame_tick - int(round(self.health.config.odometry_window / self.period))
        self._odometry_window = [e for e in self._odometry_window if e[0] >= first] + [
            (f.frame_tick, x_frame[:4].copy(), f.odometry[0], f.odometry[1], f.odometry[2])
        ]
        self._commands = {i: u for i, u in self._commands.items() if i >= f.frame_tick}
        # ...then forward to this tick with the commands applied since the frame.
        estimate = self._propagate(x_frame, f.frame_tick, f.tick)
        discrete_state.set_value(self._estimate_index, estimate)
        discrete_state.set_value(self._frame_state_index, x_frame)
        row = self._health_row(f)
        self.health_rows.append(row)
        discrete_state.set_value(self._ok_index, [float(f.ok)])
        discrete_state.set_value(self._health_index, row)

    def _health_row(self, f: _Frame) -> np.ndarray:
        """The frame's `SLAM_HEALTH_NAMES` row."""
        n_valid = f.valid_fraction * f.depth.size
        explored = f.explored
        return np.array(
            [
                float(f.ok),
                float(self.health.frame_ok),
                f.valid_fraction,
                f.fit["inlier_fraction"],
                f.fit["residual"],
                self.health.level,
                f.motion,
                f.yaw_error,
                f.n_stale,
                f.n_stale / n_valid if n_valid else np.nan,
                self.health.inlier_level,
                RELOCALISE_CODES[f.verdict],
                f.relocalised_distance,
                self.core.map.margin,
                f.score,
                1.0 - explored.mean() if explored is not None and explored.size else np.nan,
                float(f.unverified),
            ]
            + (list(f.odometry_error[:2]) if f.odometry_error is not None else [np.nan, np.nan])
            + [float(self.core.map.growths)]
        )

    def _staleness(self, depth, X_WC):
        """(rendered, stale region, new object) of a frame at pose X_WC: the map's depth
        there, `slam.health.stale_region` of its disagreement (`stale_pixels`), and the
        pixels of the whole disagreement connected to the region that show something where
        the map holds free space (`NerfSlamCore.in_free_space`; None when there is no
        region)."""
        rendered = self._render(X_WC)
        differ = stale_pixels(depth, rendered, self.staleness, self.depth_sigma)
        region = stale_region(differ, self.staleness)
        new_object = None
        if region.sum() >= max(self.staleness.min_pixels, 1):
            # The opening trims a region's rim; the object is the disagreement it is part of.
            new_object = self.core.in_free_space(
                depth,
                X_WC,
                ndimage.binary_propagation(region, mask=differ, structure=np.ones((3, 3), bool)),
            )
        return rendered, region, new_object

    def _tracking_view(self, context, frame_tick):
        """(name, color, depth, X_C0Ck, valid fraction) of the rig camera with the most returns at
        `frame_tick` (its frame_time port unconnected, or naming that tick) among those
        neither blank nor sparse (`slam.health.blank_frame`), or None: the camera tracked
        when the tracked one sees too little. Its intrinsics are the tracked camera's (the
        rig's cameras share one configuration)."""
        best = None
        c = self.health.config
        for name, color_port, depth_port, X_C0Ck in self._rig_cameras_at(context, frame_tick):
            depth = self._read_depth(depth_port, context)
            if depth.shape != self.core.camera_config.shape:
                continue
            color = self._read_color(color_port, context)
            blank, valid = blank_frame(color, depth, c.blank_valid_fraction)
            if blank or valid < c.min_valid_fraction:
                continue
            if best is None or valid > best[4]:
                best = (name, color, depth, X_C0Ck, valid)
        return best

    def _log_tracking_view(self, name, time_s):
        """Logs when tracking moves to another rig camera's view (`name`), or back (None)."""
        if name != self.tracking_camera:
            LOGGER.warning(
                "t=%.2f s: %s",
                time_s,
                f"the tracked camera sees too little: tracking on rig camera '{name}'"
                if name
                else "tracking on the tracked camera again",
            )
            self.tracking_camera = name

    def _rig_cameras_at(self, context, frame_tick):
        """(name, color port, depth port, X_C0Ck) of the other rig cameras whose frame shows
        `frame_tick` (or whose frame_time is unconnected): a dropped or late one is left
        out."""
        for (name, _), (color_port, depth_port, X_C0Ck, time_port) in zip(
            self.rig_mounts, self._rig_ports
        ):
            if self._port_tick(time_port, context, self.period) in (None, frame_tick):
                yield name, color_port, depth_port, X_C0Ck

    def _add_rig_keyframes(self, context, frame_tick, X_WC, hand_off=False):
        """Adds the other rig cameras' frames of `frame_tick` as keyframes beside the tracked
        camera's (at `X_WC`), skipping a camera whose frame shows another tick (dropped,
        late); with `hand_off`, queued for the mapping thread (`hand_off_keyframe`)."""
        add = self.core.hand_off_keyframe if hand_off else self.core.add_keyframe
        for _, color_port, depth_port, X_C0Ck in self._rig_cameras_at(context, frame_tick):
            color = self._read_color(color_port, context)
            add(
                color, self._read_depth(depth_port, context), X_WC @ X_C0Ck, counts_for_policy=False
            )

    def unmapped_view(self, depth: np.ndarray, X_WC: np.ndarray) -> bool:
        """Whether the map holds too little of the view at `X_WC` to track it: the camera lies
        outside the map's grid or in space it never observed, or fewer than
        `min_mapped_points` of the frame's returns reach mapped space
        (`NerfSlamCore.unexplored_pixels`). False for a map without an observed grid (all of
        it counts as mapped)."""
        nerf_map = self.core.map
        if not nerf_map.has_observed:
            return False
        if not nerf_map.covers(X_WC[:3, 3])[0] or nerf_map.renderer.cameras_in_solid(X_WC[None])[0]:
            return True  # Outside the grid, or in space it never observed (solid).
        unexplored = self.core.unexplored_pixels(depth, self._render(X_WC), X_WC)
        assert unexplored is not None  # The map has an observed grid.
        returns = np.isfinite(depth) & (depth > 0)
        if not returns.any():
            return False
        return float((~unexplored[returns]).mean()) < self.health.config.min_mapped_points

    def _bootstrap_unmapped_start(self, context, color, depth, X_start, frame_tick):
        """At the first trackable frame (neither blank nor sparse), while the robot is within
        the dead-reckoning limit of its start, where the map holds nothing of the view (a
        start outside what the build explored, or in a region it never saw), the map starts
        from this frame at the motion model's pose from the given start, as a SLAM system
        initialises: the map grows to hold the start's surroundings (`NerfSlamCore.cover`:
        a dense map's window moves onto a start outside its grid), and this frame (and the
        rig's) are fused as the first keyframes and committed. Without it no frame is ever
        verified there (each reaches beyond the mapped space), so tracking never
        becomes healthy and the filter brakes for good. Everything the frame did not see
        stays unknown (solid to the filter). Returns whether it bootstrapped."""
        if not self.unmapped_view(depth, X_start):
            return False
        outside = not self.core.map.covers(X_start[:3, 3])[0]
        moved = self.core.cover(X_start)  # Commits after a growth.
        self.core.add_keyframe(color, depth, X_start)
        self._add_rig_keyframes(context, frame_tick, X_start)
        # What no level camera of the ring sees, steeply above and below the start, is free
        # for a planar robot (`NerfSlamCore.assume_free`); otherwise it renders as a surface
        # centimetres ahead of every camera and no candidate, braking included, is safe.
        self.core.assume_free(
            X_start[:3, 3],
            BOOTSTRAP_FREE_RADIUS,
            covered_elevation(self.core.camera_config) - BOOTSTRAP_ELEVATION_MARGIN,
            BODY_RADIUS,
        )
        self.core.commit()
        self.bootstrapped = True
        LOGGER.warning(
            "the start's view is not in the NeRF map (%s): the map starts from the "
            "first frame at the given start pose%s; what it did not see stays "
            "unknown",
            "the start lies outside its grid"
            if outside
            else "the view reaches only space its build never observed",
            "; the map grew to hold the start" if moved else "",
        )
        return True

    def _judge_sample(self, X_WC, unexplored, new_object=None):
        """Judges tracking on the sampled points that the map should explain; returns which
        of them lie in explored space (None: no observed grid, or no sample).

        The points whose pixels reach unexplored space (`NerfSlamCore.unexplored_pixels`)
        are always left out: the map knows nothing there, so they say nothing about the
        pose (facing a region the build never saw took a correct pose's inlier fraction to
        0.05 and braked the robot for good). The points on a new object (`_staleness`) are
        left out when the rest are at least `TrackingHealthConfig.min_explained_points` of
        the sample: an object put down after mapping is no tracking fault (it took a
        correct pose's inlier fraction to 0.21). That second discount is only for a pose
        not in doubt or confirmed by relocalisation (`new_object` given): after a jump the
        old pose's view also shows surfaces in the map's free space, and the fit without it
        is what sends that frame to relocalisation."""
        pixels, points = self.core.last_pixels, self.core.last_points
        if pixels is None or points is None or not len(pixels):
            return None
        keep = np.ones(len(pixels), bool) if unexplored is None else ~unexplored.reshape(-1)[pixels]
        explored = None if unexplored is None else keep.copy()
        extra = {} if unexplored is None else {"unexplored_points": int((~keep).sum())}
        if new_object is not None:
            on_object = new_object.reshape(-1)[pixels] & keep
            if on_object.any() and (keep & ~on_object).sum() >= (
                self.health.config.min_explained_points * len(pixels)
            ):
                keep &= ~on_object
                extra["new_object_points"] = int(on_object.sum())
        if keep.all():
            return explored
        fit = (
            self.core.fit(points[np.flatnonzero(keep)], X_WC)
            if keep.any()
            else {"points": 0, "inlier_fraction": 0.0, "residual": float("nan")}
        )
        self.core.last_fit = {**fit, **extra}
        return explored

    def _jump_supported(self, explored, X_WC, X_guess):
        """Whether the view supports a jump of the tracked pose away from the motion
        model's: the map explains at least `relocalise_gain` more of the sampled points
        (those in explored space) at the tracked pose than at the motion model's. A kidnap
        within the tracker's basin does (a wall moved in the image); a slide along a
        direction the view barely constrains does not (monastery episode 16: 8.3 cm in one
        tick, 0.25 m off in all)."""
        points = self._explored_points(explored)
        if points is None or not len(points):
            return True
        gain = self.health.config.relocalise_gain
        tracked = self.core.fit(points, X_WC)["inlier_fraction"]
        return bool(tracked >= self.core.fit(points, X_guess)["inlier_fraction"] + gain)

    def _explored_points(self, explored):
        """The sampled points in explored space (all without an observed grid)."""
        points = self.core.last_points
        return points if explored is None else points[np.flatnonzero(explored)]

    def _dead_reckoning(self, context, discrete_state, x_prev, tick, first_tick):
        """A tick without a new frame: the motion model carries the estimate; the monitor
        keeps its verdict (the filter judges the frame's age, `depth_validity`)."""
        estimate = x_prev if first_tick else self._propagate(x_prev, tick - 1, tick)
        discrete_state.set_value(self._estimate_index, estimate)
        row = np.full(len(SLAM_HEALTH_NAMES), np.nan)
        row[0] = float(self.health.ok)
        row[SLAM_HEALTH_NAMES.index("inlier_level")] = self.health.inlier_level
        row[SLAM_HEALTH_NAMES.index("residual_level")] = self.health.level
        row[SLAM_HEALTH_NAMES.index("margin")] = self.core.map.margin
        self.health_rows.append(row)
        discrete_state.set_value(self._ok_index, [float(self.health.ok)])
        discrete_state.set_value(self._health_index, row)
