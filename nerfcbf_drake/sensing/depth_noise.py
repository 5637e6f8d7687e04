"""A real depth sensor's imperfections between Drake's perfect render and its consumers.

`DepthSensorModel` takes the RgbdSensor's ImageDepth32F and outputs what a real sensor's driver
would deliver at the same resolution: axial noise growing with depth, lateral jitter, holes and
flying pixels at depth discontinuities, random dropouts, a minimum and maximum range, and "no
data" reported as 0 (both "too near" and "no return", like the RealSense and Kinect drivers).
Frames can be dropped (the consumer keeps the last delivered one) or arrive late; the output
`frame_time` says which tick's pose the delivered frame shows, so consumers can judge its age.

Presets (`PRESETS`, parameters and sources in docs/depth_sensors.md):
  * `none`: Drake's image unchanged (a perfect sensor; 0 keeps meaning "touching the lens").
  * `d435`: Intel RealSense D435, stereo, per Grunnet-Jepsen et al., "Tuning depth cameras for
    best performance" (Intel white paper): RMS error = z^2 * subpixel / (f_px * B), B = 50 mm,
    subpixel = 0.08 px, MinZ = f_px * B / 126 px. We assume the sensor runs at its best mode,
    848x480, with our HFOV, and our image is a nearest-neighbour subsample of it: f_px =
    fx * 848 / width (424 px for the 120x68, fx = 60 camera: MinZ = 0.168 m, 4 mm at 1 m).
  * `kinect-v1`: Microsoft Kinect v1, structured light, per Nguyen, Izadi, Lovell, "Modeling
    Kinect sensor noise for improved 3D reconstruction and tracking" (3DIMPVT 2012):
    sigma_z = 0.0012 + 0.0019 (z - 0.4)^2 m, lateral ~0.8 px (at 640x480), range 0.5-4.0 m.
Edge, flying-pixel and dropout rates are not given by those sources: they are stated
assumptions, tunable per field.

Timing (see `timing`): the plant holds its pose over a period, so the model captures the frame
of pose x_k+1 right after the plant steps (`SENSOR_CAPTURE_OFFSET_S`) and labels it with tick
k+1's time; the estimator and the filter read it at tick k+1 with no extra delay. A latency is
taken in whole control periods, rounded up (33 ms -> one period old): in this discrete world a
sub-period latency would show the same pose, so rounding up is the conservative reading of a
continuously moving robot. Noise is seeded by (seed, tick), so runs reproduce however often the
ports are evaluated.
"""

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Optional, Tuple

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import (
    DiagramBuilder,
    LeafSystem,
    OutputPort,
)
from pydrake.systems.sensors import ImageDepth32F

from nerfcbf_drake.options import check_options, option
from nerfcbf_drake.sensing.camera import PinholeCameraConfig
from nerfcbf_drake.timing import CONTROL_PERIOD_S, SENSOR_CAPTURE_OFFSET_S

SIGMA_LAWS = ("none", "stereo", "quadratic")
D435_DISPARITY_RANGE_PX = 126  # MinZ = f_px * B / 126 (Intel tuning white paper).

# Every field of `DepthNoiseConfig` a preset sets (None there means "the preset's value").
PRESETS: dict[str, dict[str, Any]] = {
    "none": dict(
        sigma_law="none",
        baseline_m=0.0,
        subpixel=0.0,
        sensor_width_px=0,
        sigma_a_m=0.0,
        sigma_b_per_m=0.0,
        sigma_z0_m=0.0,
        lateral_sigma_px=0.0,
        min_range_m=0.0,
        max_range_m=math.inf,
        dropout=0.0,
        edge_hole_prob=0.0,
        flying_pixel_prob=0.0,
        edge_jump_rel=0.1,
        depth_unit_m=0.0,
    ),
    "d435": dict(
        sigma_law="stereo",
        baseline_m=0.050,
        subpixel=0.08,
        sensor_width_px=848,
        sigma_a_m=0.0,
        sigma_b_per_m=0.0,
        sigma_z0_m=0.0,
        lateral_sigma_px=1.0,
        min_range_m=None,  # MinZ from f_px (0.168 m for the CBF camera).
        max_range_m=10.0,
        dropout=0.01,
        edge_hole_prob=0.5,
        flying_pixel_prob=0.3,
        edge_jump_rel=0.1,
        depth_unit_m=0.001,
    ),
    "kinect-v1": dict(
        sigma_law="quadratic",
        baseline_m=0.075,
        subpixel=0.0,
        sensor_width_px=640,
        sigma_a_m=0.0012,
        sigma_b_per_m=0.0019,
        sigma_z0_m=0.4,
        lateral_sigma_px=0.8,
        min_range_m=0.5,
        max_range_m=4.0,
        dropout=0.01,
        edge_hole_prob=0.5,
        flying_pixel_prob=0.3,
        edge_jump_rel=0.1,
        depth_unit_m=0.001,
    ),
}


@dataclass
class DepthNoiseConfig:
    """Which sensor to simulate (`preset`), frame drops and latency, and how the filter reads it.

    Every sensor parameter left None takes the preset's value; `resolved()` fills them in.
    """

    preset: str = option(
        "none",
        help="the depth sensor simulated (none: Drake's render as is)",
        choices=PRESETS,
        flag="--depth-noise",
    )
    frame_drop: float = option(
        0.0,
        help="probability that a depth frame is never delivered",
        range="[0, 1)",
        flag=True,
        metavar="P",
    )
    latency_ms: float = option(
        0.0,
        help="depth frame delivery delay, ms (taken in whole control periods, rounded up)",
        range="[0, 1e4]",
        flag=True,
        metavar="MS",
    )
    # The filter's reading of this sensor (see `depth_validity`):
    max_frame_age_s: float = option(
        0.25, help="an older frame makes the filter brake (flagged), s", range="(0, 1e3]"
    )
    near_margin_m: float = option(
        0.05, help="slack on the depth below which a hole counts as too near, m", range="[0, 10]"
    )
    # Sensor parameters (None: the preset's).
    sigma_law: Optional[str] = option(
        None, help="axial noise law (null: the preset's)", choices=SIGMA_LAWS
    )
    baseline_m: Optional[float] = option(None, help="stereo baseline B, m", range="[0, 10]")
    subpixel: Optional[float] = option(
        None, help="stereo disparity RMS, px of the real sensor", range="[0, 100]"
    )
    sensor_width_px: Optional[int] = option(
        None, help="the real sensor's horizontal resolution, px", range="[0, 100000]"
    )
    sigma_a_m: Optional[float] = option(
        None, help="quadratic law: sigma = a + b (z - z0)^2; a, m", range="[0, 10]"
    )
    sigma_b_per_m: Optional[float] = option(None, help="quadratic law's b, 1/m", range="[0, 10]")
    sigma_z0_m: Optional[float] = option(None, help="quadratic law's z0, m", range="[0, 100]")
    lateral_sigma_px: Optional[float] = option(
        None, help="lateral jitter, px of the real sensor", range="[0, 100]"
    )
    min_range_m: Optional[float] = option(
        None, help="nearer pixels read 0, m (null: the preset's)", range="[0, 1e3]"
    )
    max_range_m: Optional[float] = option(
        None, help="farther pixels (and +inf) read 0, m", range="(0, inf]"
    )
    dropout: Optional[float] = option(
        None, help="probability that any pixel reads 0", range="[0, 1)"
    )
    edge_hole_prob: Optional[float] = option(
        None, help="far-side pixels of a depth edge that read 0", range="[0, 1)"
    )
    flying_pixel_prob: Optional[float] = option(
        None, help="edge pixels that read between the two sides", range="[0, 1)"
    )
    edge_jump_rel: Optional[float] = option(
        None, help="a neighbour differing by this fraction is an edge", range="[0, 100]"
    )
    depth_unit_m: Optional[float] = option(
        None, help="quantisation step of the driver's depth, m", range="[0, 1]"
    )

    def resolved(self) -> "DepthNoiseConfig":
        """A copy with every None sensor parameter set from the preset."""
        self.validate_preset()
        values = {
            k: (getattr(self, k) if getattr(self, k) is not None else v)
            for k, v in PRESETS[self.preset].items()
        }
        return dataclasses.replace(self, **values)

    def validate_preset(self) -> None:
        """Raises ValueError when `preset` (or another option) is out of its declared range."""
        check_options(self, "depth_noise.")

    @property
    def is_identity(self) -> bool:
        """True when the sensor delivers Drake's image as is, every tick (nothing to insert)."""
        return (
            self.preset == "none"
            and self.frame_drop == 0.0
            and self.latency_ms == 0.0
            and all(getattr(self, k) is None for k in PRESETS["none"])
        )

    @property
    def zero_is_no_data(self) -> bool:
        """True for a real sensor: a 0 pixel means "no measurement", not "touching the lens".

        That is every sensor but the perfect one (all parameters the `none` preset's): any
        corruption reports no data as 0, Drake's +inf (nothing in range) included.
        """
        resolved = self.resolved()
        return any(getattr(resolved, k) != v for k, v in PRESETS["none"].items())

    def latency_ticks(self, period: float = CONTROL_PERIOD_S) -> int:
        """The latency in whole control periods of `period` seconds, rounded up."""
        return int(math.ceil(self.latency_ms / (1e3 * period) - 1e-9))

    def validate(self, period: float = CONTROL_PERIOD_S) -> "DepthNoiseConfig":
        """Raises ValueError naming the key when a value is out of range."""
        check_options(self, "depth_noise.")
        r = self.resolved()
        # resolved() took every parameter a preset sets (all but d435's min_range_m).
        assert r.max_range_m is not None and r.baseline_m is not None
        assert r.sensor_width_px is not None
        if r.min_range_m is not None and not r.max_range_m > r.min_range_m:
            raise ValueError(
                f"depth_noise.max_range_m ({r.max_range_m}) must exceed "
                f"min_range_m ({r.min_range_m})"
            )
        if r.sigma_law == "stereo" and not (r.baseline_m > 0 and r.sensor_width_px > 0):
            raise ValueError(
                "depth_noise: the stereo law needs baseline_m > 0 and sensor_width_px > 0"
            )
        age = self.latency_ticks(period) * period
        if age >= self.max_frame_age_s:
            raise ValueError(
                f"depth_noise.latency_ms ({self.latency_ms:g} ms, delivered "
                f"{age * 1e3:g} ms late) must stay below max_frame_age_s "
                f"({self.max_frame_age_s:g} s): every frame would be too old"
            )
        return self


class DepthNoise:
    """The per-frame image corruption of a resolved `DepthNoiseConfig` for one camera (numpy).

    Args:
        config: a `DepthNoiseConfig` (resolved here).
        camera_config: the `camera.PinholeCameraConfig` whose images are corrupted.
    """

    def __init__(self, config: DepthNoiseConfig, camera_config: PinholeCameraConfig) -> None:
        self.config = config.resolved()
        self.config.validate()
        self.camera = camera_config
        c = self.config
        # resolved() took every parameter a preset sets (all but d435's min_range_m).
        assert c.lateral_sigma_px is not None and c.baseline_m is not None
        assert c.max_range_m is not None
        # The real sensor's focal length and our pixels per real-sensor pixel.
        scale = (c.sensor_width_px / camera_config.width) if c.sensor_width_px else 1.0
        self.f_px = camera_config.fx * scale
        self.lateral_sigma = c.lateral_sigma_px / scale
        if c.min_range_m is not None:
            self.min_range = float(c.min_range_m)
        else:  # Stereo MinZ: the largest disparity the matcher searches.
            self.min_range = self.f_px * c.baseline_m / D435_DISPARITY_RANGE_PX
        self.max_range = float(c.max_range_m)
        self._lateral: tuple[np.ndarray, float, np.ndarray, np.ndarray, np.ndarray] | None = None
        # (shift sizes, P(shift), their CDF, pixel rows, cols), lazily.

    @property
    def is_perfect(self) -> bool:
        """True when every sensor parameter is the perfect sensor's (the image passes as is)."""
        return all(getattr(self.config, k) == v for k, v in PRESETS["none"].items())

    def sigma(self, z: np.ndarray) -> np.ndarray:
        """Axial noise standard deviation (m) at z-depth z (m)."""
        c = self.config
        z = np.asarray(z, dtype=np.float64)
        if c.sigma_law == "stereo":
            assert c.subpixel is not None and c.baseline_m is not None  # resolved().
            return z**2 * c.subpixel / (self.f_px * c.baseline_m)
        if c.sigma_law == "quadratic":
            a, b, z0 = c.sigma_a_m, c.sigma_b_per_m, c.sigma_z0_m
            assert a is not None and b is not None and z0 is not None  # resolved().
            return a + b * (z - z0) ** 2
        return np.zeros_like(z)

    def corrupt(self, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """What the driver delivers for the true z-depth image `depth` (h, w): float32, 0 where
        there is no data, no NaN or inf (the perfect sensor returns `depth` unchanged).

        Sparse events (lateral shifts, dropouts, edge effects) draw only for the pixels they
        hit, so a frame costs about one Gaussian draw per pixel.
        """
        depth = np.asarray(depth, dtype=np.float32)
        if self.is_perfect:
            return depth.copy()
        c = self.config
        assert c.depth_unit_m is not None and c.dropout is not None  # resolved().
        h, w = depth.shape
        z = depth.copy()
        if self.lateral_sigma > 0.0:  # Each pixel samples the scene a little off its centre.
            z = z.reshape(-1)[self._lateral_source(rng, h, w)].reshape(h, w)
        # Drake's 0 (nearer than its depth_min) and +inf (beyond its depth_max) are no surface.
        surface = np.isfinite(z) & (z > 0.0)
        zs = np.where(surface, z, np.float32(np.inf))
        nb_min, nb_max = _neighbour_min_max(zs, surface)
        # Far side of an edge: a nearer surface next to it (the stereo / projector shadow); near
        # side: a farther one. Holes open on the far side; flying pixels land between the sides.
        with np.errstate(invalid="ignore"):  # inf - inf off the surface; masked anyway.
            far_side = surface & (zs - nb_min > c.edge_jump_rel * nb_min)
            near_side = surface & (nb_max - zs > c.edge_jump_rel * zs)
        edge = np.flatnonzero(far_side | near_side)
        u = rng.random(size=(3, edge.size))
        hole = np.zeros(h * w, dtype=bool)
        hole[edge] = far_side.reshape(-1)[edge] & (u[0] < c.edge_hole_prob)
        flies = ~hole[edge] & (u[1] < c.flying_pixel_prob)
        fly = edge[flies]
        flat = z.reshape(-1)
        other = np.where(
            far_side.reshape(-1)[fly], nb_min.reshape(-1)[fly], nb_max.reshape(-1)[fly]
        )
        flat[fly] += u[2][flies] * (other - flat[fly])
        sigma = self.sigma(np.where(surface, z, 0.0)).astype(np.float32)
        z = z + sigma * rng.standard_normal(size=(h, w), dtype=np.float32)
        if c.depth_unit_m > 0.0:
            z = np.rint(z / np.float32(c.depth_unit_m)) * np.float32(c.depth_unit_m)
        # The range is the true surface's (the matcher finds no disparity outside it).
        data = surface & (zs >= self.min_range) & (zs <= self.max_range) & (z > 0.0)
        data = data.reshape(-1)
        data[hole] = False
        data[_sparse_pixels(rng, h * w, c.dropout)] = False
        return np.where(data.reshape(h, w), z, 0.0).astype(np.float32)

    def _lateral_source(self, rng: np.random.Generator, h: int, w: int) -> np.ndarray:
        """Flat index of the pixel each pixel reads: its own, shifted by the rounded Gaussian
        jitter (sigma = `lateral_sigma` px per axis) where a shift is drawn."""
        if self._lateral is None:
            s = self.lateral_sigma * math.sqrt(2.0)
            k = np.arange(1, int(np.ceil(6 * self.lateral_sigma)) + 2)
            # P(|round(N(0, sigma^2))| = k) for k >= 1, both signs together.
            p_k = np.array([math.erfc((j - 0.5) / s) - math.erfc((j + 0.5) / s) for j in k])
            self._lateral = (
                k,
                float(p_k.sum()),
                np.cumsum(p_k) / p_k.sum(),
                np.arange(h * w) // w,
                np.arange(h * w) % w,
            )
        k, p_shift, cdf, rows0, cols0 = self._lateral
        rows, cols = rows0.copy(), cols0.copy()
        for axis, size in ((rows, h), (cols, w)):
            hit = _sparse_pixels(rng, h * w, p_shift)
            u = rng.random(size=hit.size)
            step = k[np.minimum(np.searchsorted(cdf, u), len(k) - 1)]
            sign = np.where(rng.random(size=hit.size) < 0.5, -1, 1)
            axis[hit] = np.clip(axis[hit] + sign * step, 0, size - 1)
        return rows * w + cols


def _sparse_pixels(rng: np.random.Generator, n: int, p: float) -> np.ndarray:
    """Flat indices of the pixels an event of probability p hits, each independently.

    A Poisson(n * -ln(1 - p)) number of uniform places: a pixel's hit count is then Poisson with
    mean -ln(1 - p), so it is hit (at least once) with probability exactly p.
    """
    if p <= 0.0:
        return np.empty(0, dtype=np.int64)
    return rng.integers(0, n, size=rng.poisson(-n * math.log1p(-min(p, 1.0 - 1e-12))))


def _neighbour_min_max(zs: np.ndarray, surface: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Min and max over each pixel's 3x3 neighbourhood of the surface depths (inf / -inf where
    there is none)."""
    h, w = zs.shape
    lo = np.full((h + 2, w + 2), np.inf, dtype=zs.dtype)
    lo[1:-1, 1:-1] = zs
    hi = np.full((h + 2, w + 2), -np.inf, dtype=zs.dtype)
    hi[1:-1, 1:-1] = np.where(surface, zs, -np.inf)
    # Separable: rows then columns (3 + 3 comparisons instead of 9).
    lo_r = np.minimum(np.minimum(lo[:, :-2], lo[:, 1:-1]), lo[:, 2:])
    hi_r = np.maximum(np.maximum(hi[:, :-2], hi[:, 1:-1]), hi[:, 2:])
    nb_min = np.minimum(np.minimum(lo_r[:-2], lo_r[1:-1]), lo_r[2:])
    nb_max = np.maximum(np.maximum(hi_r[:-2], hi_r[1:-1]), hi_r[2:])
    return nb_min, nb_max


class DepthSensorModel(LeafSystem):
    """Drake's depth render -> what a real depth sensor's driver delivers (see module docs).

    Ports:
      input  `depth_image`  ImageDepth32F, the true render (RgbdSensor's depth_image_32f);
      output `depth_image`  ImageDepth32F of the same size: the newest delivered frame (all 0,
                            "no data", before the first frame arrives);
      output `frame_time`   [t]: the tick time of the pose the delivered frame shows (-inf
                            before the first frame).

    Args:
        config: a `DepthNoiseConfig`.
        camera_config: the camera whose images arrive (size and intrinsics).
        seed: noise and frame-drop seed; each frame draws from (seed, tick).
        period: the camera's (= the control) period, seconds.
        offset: capture time within the period (after the plant's step).
    """

    def __init__(
        self,
        config: DepthNoiseConfig,
        camera_config: PinholeCameraConfig,
        seed: int = 0,
        period: float = CONTROL_PERIOD_S,
        offset: float = SENSOR_CAPTURE_OFFSET_S,
    ) -> None:
        super().__init__()
        self.set_name("depth_sensor_model")
        config.validate(period)
        self.noise = DepthNoise(config, camera_config)
        self.config = self.noise.config
        self.camera = camera_config
        self.seed = int(seed)
        self.period = float(period)
        self.latency_ticks = config.latency_ticks(period)
        self._shape = camera_config.shape
        self.DeclareAbstractInputPort(
            "depth_image",
            AbstractValue.Make(ImageDepth32F(camera_config.width, camera_config.height)),
        )
        # State: frames captured but not yet due [(tick, frame, dropped)], and the delivered one.
        self._state_index = self.DeclareAbstractState(
            AbstractValue.Make({"pending": [], "delivered": None})
        )
        self.DeclareInitializationUnrestrictedUpdateEvent(self._capture_initial)
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, offset, self._capture_periodic)
        self.DeclareAbstractOutputPort(
            "depth_image",
            lambda: AbstractValue.Make(ImageDepth32F(camera_config.width, camera_config.height)),
            self._calc_image,
            prerequisites_of_calc={self.all_state_ticket()},
        )
        self.DeclareVectorOutputPort(
            "frame_time", 1, self._calc_frame_time, prerequisites_of_calc={self.all_state_ticket()}
        )

    def frame(self, true_depth: np.ndarray, tick: int) -> Tuple[np.ndarray, bool]:
        """(frame, dropped) for the true image of tick `tick`, deterministic in (seed, tick)."""
        rng = np.random.default_rng([self.seed, int(tick)])
        dropped = bool(rng.random() < self.config.frame_drop)
        return self.noise.corrupt(true_depth, rng), dropped

    def _capture(self, context, state, tick):
        image = self.get_input_port(0).Eval(context)
        true_depth = np.asarray(image.data)[:, :, 0]
        if true_depth.shape != self._shape:
            raise ValueError(
                f"depth_sensor_model: image is {true_depth.shape[1]}x"
                f"{true_depth.shape[0]}, expected {self._shape[1]}x{self._shape[0]}"
            )
        frame, dropped = self.frame(true_depth, tick)
        old = context.get_abstract_state(self._state_index).get_value()
        pending = list(old["pending"]) + [(tick, frame, dropped)]
        delivered = old["delivered"]
        while pending and pending[0][0] <= tick - self.latency_ticks:
            due_tick, due_frame, due_dropped = pending.pop(0)
            if not due_dropped:
                delivered = (due_tick, due_frame)
        state.get_mutable_abstract_state(self._state_index).set_value(
            {"pending": pending, "delivered": delivered}
        )

    def _capture_initial(self, context, state):
        self._capture(context, state, int(round(context.get_time() / self.period)))

    def _capture_periodic(self, context, state):
        # The plant has just stepped: this is the pose of the coming tick.
        self._capture(context, state, int(math.floor(context.get_time() / self.period + 1e-9)) + 1)

    def _delivered(self, context):
        return context.get_abstract_state(self._state_index).get_value()["delivered"]

    def _calc_image(self, context, output):
        delivered = self._delivered(context)
        data = output.get_mutable_value().mutable_data
        data[:, :, 0] = 0.0 if delivered is None else delivered[1]

    def _calc_frame_time(self, context, output):
        delivered = self._delivered(context)
        output.SetAtIndex(0, -math.inf if delivered is None else delivered[0] * self.period)


def AddDepthSensorModel(
    builder: DiagramBuilder,
    depth_port: OutputPort,
    config: DepthNoiseConfig,
    camera_config: PinholeCameraConfig,
    seed: int = 0,
) -> Optional[DepthSensorModel]:
    """Inserts a `DepthSensorModel` after `depth_port` (an ImageDepth32F output) unless `config`
    is the perfect, punctual sensor; returns the system, or None when nothing was inserted
    (consumers then read `depth_port` itself, bit-identical to no model)."""
    if config.is_identity:
        return None
    model = DepthSensorModel(config, camera_config, seed=seed)
    builder.AddSystem(model)
    builder.Connect(depth_port, model.GetInputPort("depth_image"))
    return model
