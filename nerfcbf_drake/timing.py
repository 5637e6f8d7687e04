"""The control tick: one period, three phases in a fixed order.

Every 100 ms tick t_k runs, in this order:
  1. estimate (t_k + 0 ms): the estimator (e.g. NerfSlam) reads the image of the current pose
     x_k and the command applied over the last period, and stores its pose estimate;
  2. filter (t_k + 1 ms): the safety filter reads the image, the estimate and the nominal
     command, and stores the filtered command u_k;
  3. move (t_k + 2 ms): the plant steps x_{k+1} = f(x_k, u_k).
A simulated real depth sensor (`depth_noise`) adds two phases: it captures the image of x_{k+1}
right after the move (t_k + 2.5 ms; the frame of tick k+1), and the filter's per-pixel memory
(`depth_validity`) remembers frame k after the filter has read it (t_k + 1.5 ms).

Drake evaluates all discrete updates that share a time against the state before any of them, so
three systems updating at the same instant would each see the others' previous values and add
a sample of delay. Staggering the phases by a millisecond makes the command applied over
[t_k, t_k+1) the one computed from the image at t_k, with no extra delay.

The control step's wall-clock time, from sensing to command, is measured in its parts: NSUpdate
reports its image reads, its tracking (everything else it does) and its mapping hand-off
(`SLAM_TIMING_NAMES`, `NerfSlam`'s `timing` output), the filter its image reads, its foresight
renders and its total (`FILTER_TIMING_NAMES`, `SafetyController`'s `timing` output), and
`loop_timing` adds them up into log.csv's `loop_*` columns (`LOOP_TIMING_NAMES`; the search is
the filter's time outside image reads and foresight). `loop_timing_summary` gives their
percentiles for metrics.json.

`sample_ms` is the wall-clock sampler the benchmarks and the runtime report share.
"""

import time
from collections.abc import Callable
from typing import Dict, Mapping, Optional

import numpy as np

CONTROL_PERIOD_S = 0.1  # seconds; the paper's 10 Hz.
ESTIMATE_OFFSET_S = 0.0  # seconds after the tick.
FILTER_OFFSET_S = 0.001  # seconds after the tick.
PLANT_OFFSET_S = 0.002  # seconds after the tick.
SENSOR_MEMORY_OFFSET_S = 0.0015  # seconds after the tick (between filter and move).
SENSOR_CAPTURE_OFFSET_S = 0.0025  # seconds after the tick (after the move).

# NSUpdate's parts of a tick, ms: image reads (Drake renders them on first read), tracking
# and health (all the rest), the keyframe hand-off (inline: the mapping work itself), total.
SLAM_TIMING_NAMES = ("sensing_ms", "tracking_ms", "handoff_ms", "total_ms")
# The filter's parts of a tick, ms: image reads, foresight (the predictor's renders), total.
FILTER_TIMING_NAMES = ("sensing_ms", "foresight_ms", "total_ms")
# The control step from sensing to command, ms (log.csv columns): NSUpdate's and the filter's
# totals and their parts; a part that does not exist (no SLAM) is NaN.
LOOP_TIMING_NAMES = (
    "loop_total_ms",
    "loop_sensing_ms",
    "loop_tracking_ms",
    "loop_handoff_ms",
    "loop_foresight_ms",
    "loop_search_ms",
)
PERCENTILES = (50, 95, 99)


def sample_ms(fn: Callable[[], object], repeats: int, warmup: bool = False) -> np.ndarray:
    """Wall-clock times of `repeats` calls of fn() in milliseconds (for benchmarks).

    With `warmup`, one untimed call first (kernel loads, caches).

    Returns:
        (repeats,) float64 array.
    """
    if warmup:
        fn()
    samples = np.empty(int(repeats))
    for i in range(len(samples)):
        start = time.perf_counter()
        fn()
        samples[i] = 1e3 * (time.perf_counter() - start)
    return samples


def loop_timing(slam: Optional[np.ndarray], filter_timing: Optional[np.ndarray]) -> np.ndarray:
    """`LOOP_TIMING_NAMES` of one tick from NSUpdate's `SLAM_TIMING_NAMES` (None: no SLAM)
    and the filter's `FILTER_TIMING_NAMES` (None: not measured)."""
    f = np.full(len(FILTER_TIMING_NAMES), np.nan) if filter_timing is None else filter_timing
    f_sensing, foresight, f_total = (float(v) for v in f)
    search = f_total - f_sensing - (0.0 if np.isnan(foresight) else foresight)
    if slam is None:
        return np.array([f_total, f_sensing, np.nan, np.nan, foresight, search])
    s_sensing, tracking, handoff, s_total = (float(v) for v in slam)
    return np.array(
        [s_total + f_total, s_sensing + f_sensing, tracking, handoff, foresight, search]
    )


def loop_timing_summary(table: Mapping[str, np.ndarray]) -> Dict[str, Optional[float]]:
    """`<column>_p50`, `_p95`, `_p99` and `_max` of each `LOOP_TIMING_NAMES` column of a
    logged table (None where the column holds no number: a part that does not exist)."""
    out: Dict[str, Optional[float]] = {}
    for name in LOOP_TIMING_NAMES:
        values = np.asarray(table.get(name, []), dtype=np.float64)
        values = values[np.isfinite(values)]
        for q in PERCENTILES:
            out[f"{name}_p{q}"] = float(np.percentile(values, q)) if values.size else None
        out[f"{name}_max"] = float(values.max()) if values.size else None
    return out
