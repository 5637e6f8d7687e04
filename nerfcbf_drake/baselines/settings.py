"""NeRF-Navigation's settings (`NerfNavConfig`), apart from its torch code so that a run's
configuration (`config.TeleopConfig.nerf_nav`) loads without torch."""

from dataclasses import dataclass
from typing import Tuple

from nerfcbf_drake.options import check_options, option
from nerfcbf_drake.timing import CONTROL_PERIOD_S

PUBLISHED_FIRST_ITERATIONS = 2500  # Adam iterations of NeRF-Navigation's first plan.
PUBLISHED_REPLAN_ITERATIONS = 250  # per MPC replan.


@dataclass
class NerfNavConfig:
    """NeRF-Navigation's settings (published values noted where ours differ)."""

    horizon_s: float = option(
        2.0, help="planning horizon, s (~2 s as published, at the control period)", range="(0, 60]"
    )
    first_iterations: int = option(
        250, help="Adam iterations of the first plan (published: 2500)", range="[0, 100000]"
    )
    replan_iterations: int = option(
        25, help="Adam iterations per receding-horizon replan (published: 250)", range="[0, 100000]"
    )
    learning_rate: float = option(
        1e-2, help="Adam step (published range 1e-3..1e-2)", range="(0, 10]"
    )
    w_collision: float = option(
        1e6, help="weight of mean sigma^2 * speed over body points (published)", range="[0, 1e12]"
    )
    w_track: float = option(
        1.0, help="weight of ||u - u0||^2: stay close to the human's command", range="[0, 1e12]"
    )
    w_effort: float = option(0.1, help="weight of ||u||^2: control effort", range="[0, 1e12]")
    w_speed_limit: float = option(
        100.0, help="penalty on planned speed above the plant's limit (DI)", range="[0, 1e12]"
    )
    # The published 10 x 10 x 5 grid in a 0.1 x 0.1 x 0.04 m box; its 0.1 m sides span our
    # body sphere's diameter.
    body_points: Tuple[int, int, int] = option(
        (10, 10, 5), help="robot body points: a grid of this many along x, y, z", range="[1, 100]"
    )
    body_box: Tuple[float, float, float] = option(
        (0.1, 0.1, 0.04), help="the box the body points fill, m", range="[0, 10]"
    )
    astar_cell: float = option(0.05, help="A* initialisation's cell, m", range="(0, 10]")
    # The tensors are small (~10k points), so thread hand-off dominates: measured 4.4 ms per
    # iteration with 1 thread against 21 ms with 2 on these 2 shared cores.
    torch_threads: int = option(
        1,
        help="threads torch may use while optimising (restored after each plan)",
        range="[1, 1024]",
    )
    # ~4.6 cm from a surface with the map's beta = 1 cm...
    occupancy_density: float = option(
        1.0, help="A*'s grid is occupied where sigma exceeds this, 1/m", range="[0, 1e6]"
    )
    astar_inflate: float = option(
        0.05, help="...inflated by this (the body radius), m", range="[0, 10]"
    )
    seed: int = option(0, help="seed of the optimiser", range="[0, 4294967296)")

    def validate(self) -> "NerfNavConfig":
        check_options(self, "nerf_nav.")
        if self.horizon_s < CONTROL_PERIOD_S:
            raise ValueError(f"horizon must be at least one control period, got {self.horizon_s}")
        return self
