"""How the filter reads a real depth sensor's frame: "no data" pixels and stale frames.

A real driver reports 0 both for "nearer than the minimum range" and for "no return" (a hole,
a dropout, a surface beyond range). The barrier's pixel rules (`barrier.min_depth`) were written
for Drake's perfect render, where 0 means "touching the lens" and NaN means "no measurement".
`DepthPixelRules` translates a real sensor's frame into those rules, pixel by pixel, with a
small memory of each pixel's last valid depth:

  * a valid pixel (finite, > 0) is kept as measured;
  * a 0 pixel with a valid 8-neighbour nearer than `near_depth_m` in this frame is a hole in
    (or beside) a near surface: it reads min(nearest valid neighbour, its own last valid depth);
  * otherwise a 0 pixel whose last valid depth lies below `near_depth_m` is a near surface that
    went below the minimum range: it reads 0, the barrier's "nearer than the sensor's range"
    (too close, not free: h = d_c > 0, and the barrier refuses every move that advances towards
    it);
  * any other 0 pixel is *no data* and reads NaN: left out of the minimum, so an isolated hole
    is not an obstacle, while an image with more than `max_invalid_fraction` NaN is unusable
    and the filter brakes (the barrier's existing rule);
  * a pixel's memory is replaced by each new reading that is not NaN under these rules (a
    measurement, or a too-near value) and never expires: a surface that went below the minimum
    range stays "too near" for as long as the pixel reads 0.

`near_depth_m`: a pixel must not jump from above it to below the minimum range in one step.
Under the CBF (h_t+1 <= alpha h_t, h = d_c - depth) the next depth is at least
d_c + alpha (depth - d_c), so it falls below min range m only from depth < d_c + (m - d_c) /
alpha; `near_depth` takes the larger of that and m, plus `near_margin_m` (noise, speed terms).
The memory is per pixel, not per surface: a surface that enters the view already too near is
caught only through its valid neighbours (the second clause).

Why 0 and not an upper bound such as min range: the true depth lies in [0, min range), and an
upper bound would make h_t more negative, i.e. the CBF condition stricter. But the memory is a
number per pixel that cannot follow the robot's motion: a bound of min range stays put while
the robot keeps closing in, so after a few small steps it is no bound at all. 0 stays true
however close the surface gets; the barrier's crossing check then refuses any move that
advances along the optical axis, and h_t = d_c > 0 makes the filter accept only moves whose
prediction opens the distance (with h_t+1 <= alpha d_c).

A stale frame (dropped or late, see `depth_noise.DepthSensorModel`'s `frame_time`): when the
frame is older than `max_frame_age_s` at the filter's read, the output is all NaN, i.e.
unusable: the filter brakes and flags the step infeasible, and a warning is logged.

With the perfect sensor (`zero_is_no_data=False`) pixels pass unchanged; only the age rule acts.
"""

import logging
import math
from typing import TYPE_CHECKING, Optional, Protocol, Tuple

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.sensors import ImageDepth32F

from nerfcbf_drake.options import required
from nerfcbf_drake.sensing.camera import PinholeCameraConfig
from nerfcbf_drake.timing import CONTROL_PERIOD_S, SENSOR_MEMORY_OFFSET_S

if TYPE_CHECKING:  # Annotations only: the builder reads them duck-typed.
    from nerfcbf_drake.sensing.depth_noise import DepthNoiseConfig, DepthSensorModel


class BarrierMargins(Protocol):
    """What the pixel rules read of the filter's barrier (a `safety.cbf.CbfConfig`): sensing
    sits below the filter and does not import it."""

    d_c: Optional[float]  # A number by the time the rules are built (`options.required`).
    alpha: float


LOGGER = logging.getLogger(__name__)

STATUS_NAMES = (
    "frame_age_s",  # age of the frame at the read (inf before the first frame).
    "stale",  # 1 when the frame was too old: the output is all NaN.
    "no_data_fraction",  # pixels read as NaN (no data).
    "too_near_fraction",  # 0 pixels read as too near.
)


def near_depth(min_range: float, d_c: float, alpha: float, margin: float) -> float:
    """Depth (m) below which a pixel that then reads 0 counts as too near (module docs)."""
    reach = d_c + (min_range - d_c) / alpha if min_range > d_c else min_range
    return max(min_range, reach) + margin


class DepthPixelRules:
    """The per-pixel rules of this module for frames of one shape (numpy, frame by frame).

    Args:
        shape: (h, w) of the frames.
        min_range_m: the sensor's minimum range.
        near_depth_m: see `near_depth`.
        zero_is_no_data: False for a perfect sensor (pixels pass unchanged).
    """

    def __init__(
        self,
        shape: Tuple[int, int],
        min_range_m: float,
        near_depth_m: float,
        zero_is_no_data: bool = True,
    ):
        h, w = shape
        self.shape = (h, w)
        self.min_range = float(min_range_m)
        self.near_depth = float(near_depth_m)
        self.zero_is_no_data = bool(zero_is_no_data)
        self.last_valid = np.full(self.shape, np.inf)  # inf: never seen valid.

    def interpret(self, frame: np.ndarray) -> Tuple[np.ndarray, float, float]:
        """(image, no-data fraction, too-near fraction) for `frame` under the current memory."""
        frame = np.asarray(frame, dtype=np.float64)
        if not self.zero_is_no_data:
            return frame.astype(np.float32), 0.0, 0.0
        valid = np.isfinite(frame) & (frame > 0.0)
        v = np.where(valid, frame, np.inf)
        h, w = v.shape
        padded = np.pad(v, 1, constant_values=np.inf)
        neighbour = v.copy()
        for dy in range(3):
            for dx in range(3):
                np.minimum(neighbour, padded[dy : dy + h, dx : dx + w], out=neighbour)
        # A hole in (or beside) a near surface it still sees: as near as that surface.
        in_near_surface = ~valid & (neighbour < self.near_depth)
        # A near surface gone dark as a whole: below the minimum range.
        gone_below = ~valid & ~in_near_surface & (self.last_valid < self.near_depth)
        near = in_near_surface | gone_below
        value = np.where(in_near_surface, np.minimum(neighbour, self.last_valid), 0.0)
        out = np.where(valid, frame, np.where(near, value, np.nan))
        n = float(frame.size)
        return out.astype(np.float32), float((~valid & ~near).sum() / n), float(near.sum() / n)

    def remember(self, frame: np.ndarray) -> None:
        """Updates each pixel's last valid depth with `frame` as interpreted (measured pixels and
        too-near ones, so a hole read as near stays near if its whole surface then goes dark)."""
        image = self.interpret(frame)[0].astype(np.float64)
        known = np.isfinite(image) & (image > 0.0)
        self.last_valid = np.where(known, image, self.last_valid)

    def copy(self) -> "DepthPixelRules":
        other = DepthPixelRules(self.shape, self.min_range, self.near_depth, self.zero_is_no_data)
        other.last_valid = self.last_valid.copy()
        return other


class DepthValidity(LeafSystem):
    """A real sensor's frame -> the image the filter reads (`DepthPixelRules` + frame age).

    Ports:
      input  `depth_image`  ImageDepth32F from a `DepthSensorModel` (0 = no data);
      input  `frame_time`   [t] of that frame's pose;
      output `depth_image`  ImageDepth32F under the barrier's pixel rules (NaN = no data;
                            all NaN when the frame is older than max_frame_age_s);
      output `status`       vector named by `STATUS_NAMES`.

    The memory is updated once per period after the filter has read the frame
    (`SENSOR_MEMORY_OFFSET_S`), so the output at a tick depends on earlier frames only.
    """

    def __init__(
        self,
        camera_config: PinholeCameraConfig,
        min_range_m: float,
        near_depth_m: float,
        max_frame_age_s: float,
        zero_is_no_data: bool = True,
        period: float = CONTROL_PERIOD_S,
        offset: float = SENSOR_MEMORY_OFFSET_S,
    ):
        super().__init__()
        self.set_name("depth_validity")
        self.max_frame_age_s = float(max_frame_age_s)
        size = (camera_config.width, camera_config.height)
        self.DeclareAbstractInputPort("depth_image", AbstractValue.Make(ImageDepth32F(*size)))
        self.DeclareVectorInputPort("frame_time", 1)
        rules = DepthPixelRules(camera_config.shape, min_range_m, near_depth_m, zero_is_no_data)
        self._state_index = self.DeclareAbstractState(
            AbstractValue.Make({"rules": rules, "remembered_time": -math.inf, "stale": False})
        )
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, offset, self._remember)
        self.DeclareAbstractOutputPort(
            "depth_image", lambda: AbstractValue.Make(ImageDepth32F(*size)), self._calc_image
        )
        self.DeclareVectorOutputPort("status", len(STATUS_NAMES), self._calc_status)

    def _read(self, context):
        frame = np.asarray(self.get_input_port(0).Eval(context).data)[:, :, 0]
        frame_time = float(self.get_input_port(1).Eval(context)[0])
        return frame, frame_time

    def _evaluate(self, context):
        frame, frame_time = self._read(context)
        rules = context.get_abstract_state(self._state_index).get_value()["rules"]
        age = context.get_time() - frame_time
        stale = not age <= self.max_frame_age_s + 1e-9
        if stale:
            return np.full(frame.shape, np.nan, np.float32), [age, 1.0, 1.0, 0.0]
        image, no_data, too_near = rules.interpret(frame)
        return image, [age, 0.0, no_data, too_near]

    def _calc_image(self, context, output):
        output.get_mutable_value().mutable_data[:, :, 0] = self._evaluate(context)[0]

    def _calc_status(self, context, output):
        output.SetFromVector(self._evaluate(context)[1])

    def _remember(self, context, state):
        frame, frame_time = self._read(context)
        old = context.get_abstract_state(self._state_index).get_value()
        age = context.get_time() - frame_time
        stale = not age <= self.max_frame_age_s + 1e-9
        if stale and not old["stale"]:
            LOGGER.warning(
                "t=%.2f s: depth frame is %.0f ms old (max %.0f ms): braking until a "
                "fresh frame arrives",
                context.get_time(),
                1e3 * age,
                1e3 * self.max_frame_age_s,
            )
        rules = old["rules"]
        if frame_time > old["remembered_time"]:
            rules = rules.copy()
            rules.remember(frame)
        state.get_mutable_abstract_state(self._state_index).set_value(
            {
                "rules": rules,
                "remembered_time": max(frame_time, old["remembered_time"]),
                "stale": stale,
            }
        )


def AddDepthValidity(
    builder: DiagramBuilder,
    sensor_model: "DepthSensorModel",
    config: "DepthNoiseConfig",
    cbf_config: BarrierMargins,
) -> DepthValidity:
    """Inserts a `DepthValidity` reading `sensor_model` (a `depth_noise.DepthSensorModel`)
    with `config` (its `DepthNoiseConfig`) and the filter's `cbf_config` (d_c, alpha); returns
    the system (the filter reads its `depth_image`)."""
    noise = sensor_model.noise
    validity = DepthValidity(
        sensor_model.camera,
        noise.min_range,
        near_depth(
            noise.min_range,
            required(cbf_config.d_c, "cbf.d_c"),
            cbf_config.alpha,
            config.near_margin_m,
        ),
        config.max_frame_age_s,
        zero_is_no_data=config.zero_is_no_data,
        period=sensor_model.period,
    )
    builder.AddSystem(validity)
    builder.Connect(sensor_model.GetOutputPort("depth_image"), validity.GetInputPort("depth_image"))
    builder.Connect(sensor_model.GetOutputPort("frame_time"), validity.GetInputPort("frame_time"))
    return validity
