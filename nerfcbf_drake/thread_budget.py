"""The thread budget: how many threads each role of a run takes, set here and nowhere else.

An episode shares the machine's cores (two on the project's machine) between three roles,
and a campaign runs one episode per worker process, side by side:

  control    the simulator's thread: Drake's sensor renders, NSUpdate's tracking, the safety
             filter and its foresight renders (`NerfPredictor`, the C kernel);
  mapping    the NeRF mapping thread (`slam.handoff.MappingWorker`): keyframe fusion,
             refinement steps and commits, at a lower priority (nice) than control;
  rendering  Drake's VTK renderer: EGL, on a machine without a GPU Mesa's llvmpipe, which by
             default starts a rasteriser thread per core for every context.

`ThreadBudget` names each count; `budget_for(workers)` splits the cores between `workers`
processes; `enter_episode` applies a budget for one episode (and gives back the call that restores
torch's count), `configure_rendering` sets llvmpipe's before the first render engine exists, and
`enter_mapping_thread` lowers the mapping thread's priority. Numbers (why each count) are
in docs/nerf_map.md "Timing and threading model".
"""

import os
import threading
from dataclasses import dataclass
from typing import Callable, Optional

# The mapping thread's nice value (Linux: per thread); 0 leaves it at the control thread's.
MAPPING_NICE = int(os.environ.get("NERFCBF_MAPPING_NICE", "10"))
# llvmpipe's rasteriser threads per GL context (Mesa's LP_NUM_THREADS); 0 rasterises on the
# thread that renders. The CBF cameras' images are small (120 x 68 to 120 x 100): handing
# them to worker threads costs more than it saves, and those threads compete with control.
LLVMPIPE_THREADS = 0


@dataclass(frozen=True)
class ThreadBudget:
    """Thread counts per role (see the module docstring)."""

    # torch's intra-op threads. One count per process (torch keeps one), so control and
    # mapping share it: their tensors are small, and a second thread cost more in hand-over
    # than it saved (tracking: 130 ms with two threads against 9-21 ms with one, loaded).
    torch_threads: int = 1
    # C kernel threads of the filter's foresight renders (candidates x pixels split between
    # them; the kernel releases the GIL). The results do not depend on the count.
    foresight_threads: int = 2
    # C kernel threads of a keyframe's fusion on the mapping thread: one, so mapping never
    # takes both cores from control.
    fusion_threads: int = 1
    mapping_nice: int = MAPPING_NICE
    llvmpipe_threads: int = LLVMPIPE_THREADS


def cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def budget_for(workers: int = 1, n_cores: Optional[int] = None) -> ThreadBudget:
    """The budget of each of `workers` processes sharing `n_cores` (default: this
    process's): foresight takes the process's share of the cores, the rest one thread."""
    share = max(1, (n_cores or cores()) // max(1, int(workers)))
    return ThreadBudget(foresight_threads=share)


_current = budget_for()


def current() -> ThreadBudget:
    """The budget in effect (`use`, `enter_episode` set it)."""
    return _current


def use(budget: ThreadBudget) -> None:
    """Makes `budget` the one in effect for what this process builds from now on (a
    campaign worker: `budget_for(workers)`)."""
    global _current
    _current = budget


def enter_episode(budget: Optional[ThreadBudget] = None) -> Callable[[], None]:
    """Makes `budget` (default: the one in effect) current and torch run on its thread
    count for an episode; returns the call that restores the previous ones."""
    import torch

    global _current
    previous, previous_threads = _current, torch.get_num_threads()
    _current = budget or _current
    torch.set_num_threads(_current.torch_threads)
    configure_rendering(_current)

    def restore() -> None:
        global _current
        _current = previous
        torch.set_num_threads(previous_threads)

    return restore


def configure_rendering(budget: Optional[ThreadBudget] = None) -> None:
    """Sets llvmpipe's thread count (LP_NUM_THREADS) unless the environment sets it: read
    when a GL context is made, so call this before the first render engine
    (`sensing.drake_render` does)."""
    os.environ.setdefault("LP_NUM_THREADS", str((budget or _current).llvmpipe_threads))


def enter_mapping_thread(budget: Optional[ThreadBudget] = None) -> None:
    """Called on the mapping thread: lowers its priority to the budget's nice value, so the
    control loop wins the cores whenever both want them (Linux: nice is per thread)."""
    nice = (budget or _current).mapping_nice
    if nice and hasattr(os, "setpriority"):
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
        except OSError:
            pass
