"""What the paper experiments run: the `Plan` (how much), and the campaign suite it makes.

`paper_suite(plan, predictor, seed)` is the one definition of the paper's closed-loop
settings: one campaign part per setting (`suite.SuitePart`), family `paper-runs` (run k of a
setting uses seed `seed + k`, which draws the CBF's candidates and a small perturbation of the
start, `generator.paper_run_start`), Room1, the front camera, straight at the wall. The
campaign engine plans, runs and stores the episodes (`campaign.suite.run_suite`); the shipped
`campaign/suites/paper.yaml` is the same settings with 50 uniformly perturbed starts each
(family `paper`; a test checks the two agree).
"""

import dataclasses
from dataclasses import dataclass, field
from typing import Any, List, Optional

import numpy as np

from nerfcbf_drake.baselines.density import DENSITY_BETA, DENSITY_TRUNCATION, density_at_distance
from nerfcbf_drake.baselines.nerf_navigation import (
    PUBLISHED_FIRST_ITERATIONS,
    PUBLISHED_REPLAN_ITERATIONS,
    NerfNavConfig,
)
from nerfcbf_drake.campaign.config import CAMPAIGN_STEP_BUDGET_MS, Family
from nerfcbf_drake.campaign.suite import SuiteConfig, SuitePart
from nerfcbf_drake.config import TeleopConfig
from nerfcbf_drake.robots.plants import BODY_RADIUS
from nerfcbf_drake.safety.cbf import CbfConfig

PAPER_DENSITY_DC = (-20.0, -30.0, -40.0)  # 1/m; the paper's density-CBF d_c values.
DC_SWEEP = (0.1, 0.5, 0.9)
ALPHA_SWEEP = (0.25, 0.5, 0.75)
FAR_M = 1.0  # meters; "far from the wall" for NeRF-Navigation's early-intervention claim.
FAMILY: Family = "paper-runs"  # campaign.generator: the paper experiments' seeded runs.
SCENE = "room1"
PART_TIMEOUT_S = 1800.0  # wall seconds an episode may take on Ray (a published-count plan).


@dataclass
class Plan:
    """How much of everything to run."""

    duration: float = 10.0  # seconds of simulated time per run (the paper's 10 s).
    runs: int = 5  # runs per setting and predictor (the paper's 5).
    sweep_runs: int = 5
    nav_runs: int = 5
    density_runs: int = 5
    # NeRF-Navigation at 1/5 of the published 2500/250 iterations, so that its 20 runs (two
    # plants, ours and the reference) fit the 30-minute budget with the rest.
    nav: NerfNavConfig = field(
        default_factory=lambda: NerfNavConfig(first_iterations=500, replan_iterations=50)
    )
    runtime_repeats: int = 30
    published_nav_timing: bool = True  # also time one plan at the published iteration counts.
    # One closed-loop run per plant at the published 2500/250 iterations (ground-truth density),
    # to see whether the scaled counts change the outcome; its duration in seconds, 0: none.
    published_nav_run_s: float = 10.0
    slice_resolution: float = 0.025  # meters.
    video: bool = True
    # Online mapping of the NeRF rows. "inline" refines the map inside the tick that added the
    # keyframe; with "thread" the commits land at wall-clock-dependent ticks (two runs of one
    # seed differed by 0.2 m/s in command). See docs/experiments.md, reproducibility.
    mapping: str = "inline"


def make_plan(quick: bool) -> Plan:
    """The full run (the paper's protocol) or `--quick` (one short run of each)."""
    if not quick:
        return Plan()
    return Plan(
        duration=4.0,
        runs=1,
        sweep_runs=1,
        nav_runs=1,
        density_runs=1,
        nav=NerfNavConfig(horizon_s=1.0, first_iterations=20, replan_iterations=4),
        runtime_repeats=5,
        published_nav_timing=False,
        published_nav_run_s=0.0,
        slice_resolution=0.1,
        video=True,
    )


def predictors_for(predictor: str) -> List[str]:
    """The predictors each setting runs with: ours first, then the ground-truth reference."""
    return [predictor] if predictor == "ground-truth" else [predictor, "ground-truth"]


@dataclass
class PaperSetup:
    """What the report's parts outside the episodes share (runtime table, density slices,
    render strip): the plan, the 'ours' predictor, the seed, Room1, the paper's start pose and
    the ground-truth density cache."""

    plan: Plan
    predictor: str
    seed: int
    scene: Any
    start: np.ndarray
    cache_dir: str

    @property
    def predictors(self) -> List[str]:
        """Ours first, then the ground-truth reference."""
        return predictors_for(self.predictor)


def make_setup(plan: Plan, predictor: str, seed: int) -> PaperSetup:
    """The setup on the shipped Room1 (the scene of every part)."""
    from nerfcbf_drake.cache import cache_root
    from nerfcbf_drake.scenes.scene import default_start_pose, load_scene

    scene = load_scene(None)
    return PaperSetup(
        plan,
        predictor,
        seed,
        scene,
        np.asarray(default_start_pose(scene), dtype=np.float64),
        # Ground-truth density grids are cached by content hash (the campaign's episodes use
        # the same cache), so runs and CI reuse them.
        str(cache_root() / "density"),
    )


def density_margin() -> tuple:
    """(margin_m, d_c) of the density-CBF row of ours: the density 0.10 m beyond the body
    radius, or as far as the SDF truncation allows, or at most 5 beta beyond the body: further
    out a sharp density (beta = 3 mm) is ~1e-14 /m, down in the map's free-space floor, and
    the level set means nothing."""
    margin_m = min(
        BODY_RADIUS + 0.10,
        DENSITY_TRUNCATION - 2.0 * DENSITY_BETA,
        BODY_RADIUS + 5.0 * DENSITY_BETA,
    )
    return margin_m, -density_at_distance(margin_m)


def density_part(dc: float) -> str:
    """The part name of the density CBF with `dc` (a paper value, or ours, the margin's)."""
    return f"density-cbf{dc:g}" if dc in PAPER_DENSITY_DC else "density-cbf-margin"


def sweep_part(name: str, value: float) -> str:
    """The part of the d_c (`name` "dc") or alpha sweep at `value`; the sweeps' centre,
    d_c = 0.1 and alpha = 0.5, is the single-integrator part itself."""
    centre = {"dc": 0.1, "alpha": 0.5}[name]
    return "si-cbf" if value == centre else f"sweep-{name}-{value:g}"


def _part(
    plan: Plan,
    seed: int,
    predictors: List[str],
    name: str,
    description: str,
    dynamics: str,
    controller: str,
    runs: int,
    nav: Optional[NerfNavConfig] = None,
    duration: Optional[float] = None,
    **cbf,
) -> SuitePart:
    return SuitePart(
        name=name,
        description=description,
        scenes=[SCENE],
        robots=[dynamics],
        controller=controller,
        predictors=list(predictors),
        families=[FAMILY],
        episodes=runs * len(predictors),  # Round robin: `runs` per predictor.
        episode_seconds=duration or plan.duration,
        seed=seed,
        timeout_s=PART_TIMEOUT_S,
        workers=0,
        episode_logs=True,
        nerf_nav=dataclasses.replace(nav or plan.nav),
        run=TeleopConfig(
            mapping=plan.mapping,
            rig="front",  # The paper's camera.
            forward_magnitude=1.0,
            # The paper's candidate search (Gaussian batches), unless a setting says otherwise;
            # d_c and beta the robot's (the paper's 0.1 m and 1 s for the planar robots).
            cbf=CbfConfig(
                **{
                    "d_c": None,
                    "beta": None,
                    "search": "paper",
                    "step_budget_ms": CAMPAIGN_STEP_BUDGET_MS,
                    **cbf,
                }
            ),
        ),
    )


def paper_suite(plan: Plan, predictor: str, seed: int) -> SuiteConfig:
    """Every closed-loop setting of the paper experiments as a campaign part, in the report's
    order (see the module docstring)."""
    preds = predictors_for(predictor)

    def part(*args, **kwargs) -> SuitePart:
        return _part(plan, seed, preds, *args, **kwargs)

    si, cbf = ("single", "visual-cbf"), "visual CBF"
    parts = [
        part("si-cbf", f"{cbf}, single integrator", *si, plan.runs, d_c=0.1, alpha=0.5),
        part(
            "di-cbf", f"{cbf}, double integrator", "double", "visual-cbf", plan.runs,
            d_c=0.1, alpha=0.5, beta=1.0,
        ),
    ]  # fmt: skip
    for dynamics in ("single", "double"):
        parts.append(
            part(
                f"nav-{dynamics[0]}i",
                f"NeRF-Navigation, {dynamics} integrator",
                dynamics,
                "nerf-navigation",
                plan.nav_runs,
            )
        )
    if plan.published_nav_run_s:
        published = dataclasses.replace(
            plan.nav,
            first_iterations=PUBLISHED_FIRST_ITERATIONS,
            replan_iterations=PUBLISHED_REPLAN_ITERATIONS,
        )
        for dynamics in ("single", "double"):
            parts.append(
                _part(
                    plan,
                    seed,
                    ["ground-truth"],
                    f"nav-published-{dynamics}",
                    f"NeRF-Navigation at the published iteration counts, {dynamics} integrator",
                    dynamics,
                    "nerf-navigation",
                    1,
                    nav=published,
                    duration=plan.published_nav_run_s,
                )
            )
    for dc in DC_SWEEP:
        if sweep_part("dc", dc) != "si-cbf":
            parts.append(
                part(sweep_part("dc", dc), f"d_c sweep, d_c = {dc:g} m", *si, plan.sweep_runs,
                     d_c=dc, alpha=0.5)
            )  # fmt: skip
    for alpha in ALPHA_SWEEP:
        if sweep_part("alpha", alpha) != "si-cbf":
            parts.append(
                part(sweep_part("alpha", alpha), f"alpha sweep, alpha = {alpha:g}", *si,
                     plan.sweep_runs, d_c=0.1, alpha=alpha)
            )  # fmt: skip
    # Density CBF: the paper's d_c values, then one from a physical margin (ours).
    margin_m, margin_dc = density_margin()
    for dc in list(PAPER_DENSITY_DC) + [margin_dc]:
        what = (
            f"d_c = {dc:g} /m (paper)"
            if dc in PAPER_DENSITY_DC
            else f"d_c = density {100 * (margin_m - BODY_RADIUS):.1f} cm beyond the body (ours)"
        )
        parts.append(
            part(density_part(dc), f"density CBF, {what}", "single", "density-cbf",
                 plan.density_runs, d_c=dc, alpha=0.5)
        )  # fmt: skip
    return SuiteConfig(
        description=(
            "The paper's Section V experiments (diagrams.paper_experiments): every closed-loop "
            f"setting as a campaign part of seeded runs (family `{FAMILY}`), Room1, front "
            "camera, straight at the wall."
        ),
        parts=parts,
    )
