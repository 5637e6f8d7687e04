"""NeRF-Navigation (Adamkiewicz et al. 2022, DESIGN.md section 7), adapted to teleop.

As the paper did: every control step it optimises the commands of a short horizon of the
plant's own dynamics for
    J = w_track * sum_k ||u_k - u0||^2 + w_effort * sum_k ||u_k||^2
        + w_collision * sum_k mean_j sigma(p_k+1 + R(yaw_k+1) b_j)^2 * ||v_k||,
(u0 the human's command, held over the horizon: "stay close to the human's intended motion"),
b_j points filling the robot body, w_collision = 1e6 as published, with Adam through torch
autograd of the density (`density.DensityField`). The first plan starts from an A* path
(`astar`) on an occupancy grid of the thresholded density towards where the nominal command would
take the robot over the horizon; later plans warm-start from the previous plan shifted by one
step (receding horizon). The first command of each plan is applied. There is no safety
fallback: the method has none.
"""

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import numpy.typing as npt
import torch

from nerfcbf_drake.baselines.astar import OccupancyGrid, astar
from nerfcbf_drake.baselines.density import DensityField
from nerfcbf_drake.baselines.settings import (  # noqa: F401 (re-exported)
    PUBLISHED_FIRST_ITERATIONS,
    PUBLISHED_REPLAN_ITERATIONS,
    NerfNavConfig,
)
from nerfcbf_drake.options import required
from nerfcbf_drake.robots.dynamics import PlanarModel
from nerfcbf_drake.safety.barrier import min_depth
from nerfcbf_drake.safety.cbf import CbfConfig
from nerfcbf_drake.safety.filter import SafetyController
from nerfcbf_drake.sensing.camera import PinholeCameraConfig
from nerfcbf_drake.timing import CONTROL_PERIOD_S, FILTER_OFFSET_S


def body_points(config: NerfNavConfig) -> np.ndarray:
    """(P, 3) body-frame points filling the robot body box (x forward, y left, z up)."""
    nx, ny, nz = config.body_points
    sx, sy, sz = config.body_box
    axes = [
        np.linspace(-s / 2, s / 2, n) if n > 1 else np.zeros(1)
        for s, n in ((sx, nx), (sy, ny), (sz, nz))
    ]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return grid


def _rotate_t(yaw: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(yaw), torch.sin(yaw)
    return torch.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], dim=-1)


def rollout_torch(
    model: PlanarModel, x0: npt.ArrayLike, U: torch.Tensor, dt: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Differentiable rollout of a planar `model` over a horizon of commands U (H, C).

    Same discretisation as `dynamics` except: kinematic models move along the heading of the
    step's start (exact for zero yaw rate); speed saturation of a model with a velocity state
    (the double integrator) is left to a penalty. Returns positions (H, 3) of states 1..H, yaws
    (H,), and the world speed (H,) of each step.
    """
    x0 = torch.as_tensor(x0, dtype=torch.float32)
    H = U.shape[0]
    yaw_rate = U[:, model.command_names.index("yaw_rate")]
    yaw_start = x0[3] + torch.cumsum(yaw_rate, dim=0) * dt - yaw_rate * dt  # heading at step k.
    yaws = yaw_start + yaw_rate * dt
    # Body-frame (forward, left) part of the command: velocity or acceleration.
    planar = (
        U[:, :2] if model.can_strafe else torch.stack([U[:, 0], torch.zeros_like(U[:, 0])], dim=-1)
    )
    if model.command_is_acceleration:
        a_world = _rotate_t(yaw_start, planar)
        v_next = x0[4:6] + torch.cumsum(a_world * dt, dim=0)
        v_prev = torch.cat([x0[None, 4:6], v_next[:-1]], dim=0)
        step_xy = 0.5 * (v_prev + v_next) * dt
        speed = torch.linalg.norm(v_next, dim=-1)
    else:
        v_world = _rotate_t(yaw_start, planar)
        step_xy = v_world * dt
        speed = torch.linalg.norm(v_world + 1e-12, dim=-1)
    xy = x0[:2] + torch.cumsum(step_xy, dim=0)
    positions = torch.cat([xy, x0[2].expand(H, 1)], dim=1)
    return positions, yaws, speed


@dataclass
class PlanInfo:
    """What one NeRF-Navigation plan did."""

    iterations: int
    cost_history: list[float]  # total cost before each Adam step, then the final cost.
    final_collision: float  # collision term of the returned plan.
    max_body_density: float  # largest body-point density along the returned plan (1/m).
    compute_ms: float
    astar_path: list[list[float]] = field(
        default_factory=list
    )  # world xy of the A* initialisation.


class NerfNavigationPlanner:
    """NeRF-Navigation's trajectory optimiser on a planar model, independent of Drake.

    Args:
        model: a `dynamics.PlanarModel`.
        density: a `DensityField` (torch queries must be differentiable).
        config: `NerfNavConfig`.
        bounds_xy: ((x_lo, y_lo), (x_hi, y_hi)) of the occupancy grid for A*.
        dt: spacing of the plan's states (the control period).
    """

    def __init__(
        self,
        model: PlanarModel,
        density: DensityField,
        config: Optional[NerfNavConfig] = None,
        bounds_xy: Optional[tuple[Sequence[float], Sequence[float]]] = None,
        dt: float = CONTROL_PERIOD_S,
    ) -> None:
        self.model = model
        self.density = density
        self.config = (config or NerfNavConfig()).validate()
        self.dt = dt
        self.horizon = max(1, int(round(self.config.horizon_s / dt)))
        self.bounds_xy = bounds_xy
        self._body = torch.as_tensor(body_points(self.config), dtype=torch.float32)
        self._plan: Optional[np.ndarray] = None  # (H, C) warm start.
        self.grid: Optional[OccupancyGrid] = None
        self.history: list[PlanInfo] = []  # PlanInfo per step.

    def reset(self) -> None:
        """Forgets the warm start and the plan history (a new episode)."""
        self._plan = None
        self.history = []

    # -- pieces --------------------------------------------------------------------------
    def nominal_rollout(self, state: npt.ArrayLike, u0: np.ndarray) -> np.ndarray:
        """(H, S) states of the horizon under the nominal command held."""
        states, out = np.asarray(state, float)[None], []
        for _ in range(self.horizon):
            states = self.model.step(states, u0[None], self.dt)
            out.append(states[0])
        return np.array(out)

    def occupancy(self, z: float) -> OccupancyGrid:
        """The A* occupancy grid at height z (built on first use)."""
        if self.grid is None:
            if self.bounds_xy is None:
                raise ValueError("A* needs bounds_xy for its occupancy grid")
            c = self.config
            self.grid = OccupancyGrid(
                self.density,
                self.bounds_xy[0],
                self.bounds_xy[1],
                z,
                c.astar_cell,
                c.occupancy_density,
                c.astar_inflate,
            )
        return self.grid

    def astar_initialisation(
        self, state: npt.ArrayLike, u0: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Commands (H, C) following an A* path towards the nominal horizon's end point."""
        state = np.asarray(state, float)
        nominal = self.nominal_rollout(state, u0)
        grid = self.occupancy(state[2])
        path_cells = astar(grid, grid.cell_of(state[:2]), grid.cell_of(nominal[-1, :2]))
        points = [state[:2]] + [grid.centre(c) for c in path_cells[1:]]
        if len(path_cells) > 1 and grid.cell_of(nominal[-1, :2]) == path_cells[-1]:
            points[-1] = nominal[-1, :2]
        path = np.array(points)
        # Walk the path at the nominal's pace (its per-step advance), stopping at its end.
        advance = np.linalg.norm(np.diff(np.vstack([state[:2], nominal[:, :2]]), axis=0), axis=1)
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(seg)])
        targets = np.minimum(np.cumsum(advance), arc[-1])
        waypoints = np.stack(
            [np.interp(targets, arc, path[:, 0]), np.interp(targets, arc, path[:, 1])], axis=1
        )
        U = self._commands_through(state, waypoints, u0)
        return U, path

    def _commands_through(
        self, state: np.ndarray, waypoints: np.ndarray, u0: np.ndarray
    ) -> np.ndarray:
        """Commands whose rollout passes (approximately) through planar waypoints (H, 2)."""
        m = self.model
        U = np.tile(np.asarray(u0, float), (self.horizon, 1))
        prev = np.vstack([state[:2], waypoints[:-1]])
        v_world = (waypoints - prev) / self.dt
        yaw = state[3]
        if m.command_is_acceleration:
            v_prev = np.vstack([state[4:6], v_world[:-1]])
            a_world = (v_world - v_prev) / self.dt
            vec = a_world
        else:
            vec = v_world
        c, s = np.cos(yaw), np.sin(yaw)
        body = np.stack([c * vec[:, 0] + s * vec[:, 1], -s * vec[:, 0] + c * vec[:, 1]], axis=1)
        if not m.can_strafe:
            U[:, 0] = body[:, 0]
        else:
            U[:, :2] = body
        return m.clip_command(U)

    def cost_terms(
        self, state: np.ndarray, U: torch.Tensor, u0: np.ndarray
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(total, collision, max body density) for commands U (H, C) (torch)."""
        c = self.config
        positions, yaws, speed = rollout_torch(self.model, state, U, self.dt)
        cy, sy = torch.cos(yaws), torch.sin(yaws)
        b = self._body
        offsets = torch.stack(
            [
                cy[:, None] * b[None, :, 0] - sy[:, None] * b[None, :, 1],
                sy[:, None] * b[None, :, 0] + cy[:, None] * b[None, :, 1],
                b[None, :, 2].expand(len(yaws), -1),
            ],
            dim=-1,
        )
        pts = positions[:, None, :] + offsets  # (H, P, 3)
        sigma = self.density(pts.reshape(-1, 3)).reshape(pts.shape[:2]).float()
        collision = c.w_collision * ((sigma**2).mean(dim=1) * speed).sum()
        u0_t = torch.as_tensor(u0, dtype=torch.float32)
        track = c.w_track * ((U - u0_t) ** 2).sum()
        effort = c.w_effort * (U**2).sum()
        total = collision + track + effort
        if self.model.command_is_acceleration:
            over = torch.relu(speed - self.model.limits.max_speed)
            total = total + c.w_speed_limit * (over**2).sum()
        return total, collision, sigma.max()

    def _project(self, U: torch.Tensor) -> None:
        with torch.no_grad():
            U.copy_(
                torch.as_tensor(self.model.clip_command(U.detach().numpy()), dtype=torch.float32)
            )

    def optimise(
        self, state: np.ndarray, u0: np.ndarray, U_init: np.ndarray, iterations: int
    ) -> tuple[np.ndarray, list[float], float, float]:
        """(commands (H, C), cost history, collision term, max body density) after
        `iterations` Adam steps from `U_init`, with torch on `torch_threads` threads."""
        previous = torch.get_num_threads()
        if self.config.torch_threads > 0:
            torch.set_num_threads(self.config.torch_threads)
        try:
            return self._optimise(state, u0, U_init, iterations)
        finally:
            torch.set_num_threads(previous)

    def _optimise(
        self, state: np.ndarray, u0: np.ndarray, U_init: np.ndarray, iterations: int
    ) -> tuple[np.ndarray, list[float], float, float]:
        """Adam (Kingma & Ba; torch.optim.Adam's defaults) with projection onto the limits.

        Written out rather than torch.optim.Adam, whose first construction imports torch's
        compiler stack (~2-5 s here), which would be charged to the first plan.
        """
        lr, b1, b2, eps = self.config.learning_rate, 0.9, 0.999, 1e-8
        U = torch.tensor(np.asarray(U_init, np.float32), requires_grad=True)
        m = torch.zeros_like(U)
        v = torch.zeros_like(U)
        history = []
        for k in range(1, iterations + 1):
            total, _, _ = self.cost_terms(state, U, u0)
            history.append(float(total.detach()))
            (grad,) = torch.autograd.grad(total, U)
            with torch.no_grad():
                m.mul_(b1).add_(grad, alpha=1.0 - b1)
                v.mul_(b2).addcmul_(grad, grad, value=1.0 - b2)
                step = lr * (m / (1.0 - b1**k)) / ((v / (1.0 - b2**k)).sqrt() + eps)
                U.sub_(step)
            self._project(U)
        with torch.no_grad():
            total, collision, sigma_max = self.cost_terms(state, U, u0)
        history.append(float(total))
        return U.detach().numpy().astype(np.float64), history, float(collision), float(sigma_max)

    # -- one control step -----------------------------------------------------------------
    def plan(self, state: npt.ArrayLike, u0: npt.ArrayLike) -> tuple[np.ndarray, PlanInfo]:
        """Plans from `state` for nominal `u0`; returns (first command, PlanInfo)."""
        start = time.perf_counter()
        state = np.asarray(state, dtype=np.float64).reshape(-1)
        u0 = self.model.clip_command(np.asarray(u0, dtype=np.float64).reshape(-1))[0]
        path: list[np.ndarray] | np.ndarray = []  # The A* path (first plans only).
        freeze = getattr(self.density, "freeze", None)
        if freeze is not None:
            freeze()  # One consistent snapshot of a map that is being updated online.
        if self._plan is None:
            U_init, path = self.astar_initialisation(state, u0)
            iterations = self.config.first_iterations
        else:
            U_init = np.vstack([self._plan[1:], self._plan[-1:]])
            iterations = self.config.replan_iterations
        U, history, collision, sigma_max = self.optimise(state, u0, U_init, iterations)
        if not np.all(np.isfinite(U)):
            U = np.tile(self.model.brake_command(state, self.dt), (self.horizon, 1))
        self._plan = U
        info = PlanInfo(
            iterations=iterations,
            cost_history=history,
            final_collision=collision,
            max_body_density=sigma_max,
            compute_ms=1e3 * (time.perf_counter() - start),
            astar_path=[list(map(float, p)) for p in path],
        )
        self.history.append(info)
        return self.model.clip_command(U[0])[0], info


class NerfNavigationController(SafetyController):
    """NeRF-Navigation as a LeafSystem with `VisualCbfFilter`'s ports and timing.

    The warm-start plan lives in the planner (a member, not Drake state, as heavy map state
    does in this project); it resets at the first tick. Diagnostics: `h` is the visual barrier
    of the current image (d_c - min depth [+ beta ||v||]), for comparison only, never used by
    the planner; `h_next` is NaN; `candidates` holds the Adam iterations of the step;
    `infeasible` is 1 when the returned plan still puts a body point above the occupancy
    density (the planner itself believes the plan collides).
    """

    def __init__(
        self,
        model: PlanarModel,
        planner: NerfNavigationPlanner,
        camera_config: PinholeCameraConfig,
        cbf_config: CbfConfig,
        period: float = CONTROL_PERIOD_S,
        offset: float = FILTER_OFFSET_S,
    ) -> None:
        super().__init__(model, "nerf_navigation", period, offset)
        self.planner = planner
        self._camera = camera_config
        self._cbf = cbf_config

    def episode_metrics(self) -> dict[str, list[float]]:
        """The plans of the episode: each plan's wall-clock ms and Adam iterations, and the
        first plan's total cost before its first and after its last iteration."""
        history = self.planner.history
        return {
            "plan_ms": [p.compute_ms for p in history],
            "plan_iterations": [p.iterations for p in history],
            "first_plan_cost": (
                [history[0].cost_history[0], history[0].cost_history[-1]] if history else []
            ),
        }

    def decide(
        self, depth: np.ndarray, u0: np.ndarray, state: np.ndarray, step_index: int
    ) -> tuple[np.ndarray, np.ndarray]:
        if step_index == 0:
            self.planner.reset()
        start = time.perf_counter()
        observed = float(min_depth(depth, self._camera.depth_max)[0])
        speed = float(np.linalg.norm(self.model.velocity_world(state[None])[0]))
        beta = required(self._cbf.beta, "cbf.beta") if self.model.has_velocity_state else 0.0
        h = required(self._cbf.d_c, "cbf.d_c") - observed + beta * speed
        nominal_ok = bool(np.all(np.isfinite(u0)))
        fault = not (nominal_ok and np.all(np.isfinite(state)))
        if not fault:
            command, info = self.planner.plan(state, u0)
            iterations, flagged = (
                info.iterations,
                (info.max_body_density > self.planner.config.occupancy_density),
            )
        else:
            # Not a safety fallback (the method has none): nothing to plan from or for.
            command, iterations, flagged = self.model.brake_command(state, self.period), 0, True
        u0_exec = self.model.clip_command(u0)[0] if nominal_ok else np.zeros_like(u0)
        intervention = float(np.linalg.norm(command - u0_exec))
        return command, np.array(
            [
                h,
                np.nan,
                intervention,
                float(intervention > 1e-9 or not nominal_ok),
                float(flagged),
                iterations,
                1e3 * (time.perf_counter() - start),
                observed,
                float(fault),
            ]
        )
