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

`sample_ms` is the wall-clock sampler the benchmarks and the runtime report share.
"""

import time
from collections.abc import Callable

import numpy as np

CONTROL_PERIOD_S = 0.1  # seconds; the paper's 10 Hz.
ESTIMATE_OFFSET_S = 0.0  # seconds after the tick.
FILTER_OFFSET_S = 0.001  # seconds after the tick.
PLANT_OFFSET_S = 0.002  # seconds after the tick.
SENSOR_MEMORY_OFFSET_S = 0.0015  # seconds after the tick (between filter and move).
SENSOR_CAPTURE_OFFSET_S = 0.0025  # seconds after the tick (after the move).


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
