"""The baselines in isolation: density fields, the density CBF, A* and NeRF-Navigation."""

import numpy as np
import pytest
import torch
from conftest import WallPredictor
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import Simulator
from pydrake.systems.sensors import ImageDepth32F

from nerfcbf_drake import baselines as b
from nerfcbf_drake.robots.dynamics import make_model
from nerfcbf_drake.robots.plants import BODY_RADIUS
from nerfcbf_drake.safety.cbf import CbfConfig
from nerfcbf_drake.safety.filter import DIAGNOSTIC_NAMES
from nerfcbf_drake.sensing.camera import planar_poses_to_X_WC
from nerfcbf_drake.timing import FILTER_OFFSET_S

WALL_X = 3.0  # meters; the analytic wall is the plane x = WALL_X, free space at x < WALL_X.
Z = 0.0


def wall_density(voxel=0.02):
    """density of a 2 m thick wall x >= WALL_X (analytic SDF WALL_X - x) on a grid."""
    return b.GridDensity.from_function(
        lambda p: WALL_X - p[:, 0],
        lo=(-1.0, -1.0, Z - 0.06),
        hi=(WALL_X + 2.0, 1.0, Z + 0.06),
        voxel=voxel,
    )


def depth_image(array):
    image = ImageDepth32F(array.shape[1], array.shape[0])
    image.mutable_data[:] = array[:, :, None]
    return image


def step_system(system, predictor, state, u0):
    """One filter-phase update of a controller system; returns (command, diagnostics)."""
    context = system.CreateDefaultContext()
    depth = predictor.predict_depth(planar_poses_to_X_WC(np.asarray(state)[None, :4]))[0]
    system.GetInputPort("depth_image").FixValue(context, AbstractValue.Make(depth_image(depth)))
    system.GetInputPort("nominal_command").FixValue(context, np.asarray(u0, float))
    system.GetInputPort("state_estimate").FixValue(context, np.asarray(state, float))
    Simulator(system, context).AdvanceTo(FILTER_OFFSET_S + 1e-4)
    diagnostics = dict(zip(DIAGNOSTIC_NAMES, system.GetOutputPort("diagnostics").Eval(context)))
    return np.array(system.GetOutputPort("command").Eval(context)), diagnostics


def check_ports(system, model):
    assert system.GetInputPort("depth_image") is not None
    assert system.GetInputPort("nominal_command").size() == model.command_size
    assert system.GetInputPort("state_estimate").size() == model.state_size
    assert system.GetOutputPort("command").size() == model.command_size
    assert system.GetOutputPort("diagnostics").size() == len(DIAGNOSTIC_NAMES)


# -- densities ---------------------------------------------------------------------------


def test_density_values_inverse_and_agreement_with_the_map():
    beta = b.DENSITY_BETA
    np.testing.assert_allclose(b.sdf_to_density(np.array([0.0]))[0], 0.5 / beta)
    np.testing.assert_allclose(b.sdf_to_density(np.array([-1.0]))[0], 1.0 / beta, rtol=1e-6)
    d = 0.03
    np.testing.assert_allclose(b.density_at_distance(d), 1.0 / beta / (1.0 + np.exp(d / beta)))
    np.testing.assert_allclose(b.distance_at_density(b.density_at_distance(d)), d, rtol=1e-9)
    t = torch.tensor([0.0, 0.03])
    np.testing.assert_allclose(b.sdf_to_density(t).numpy(), b.sdf_to_density(t.numpy()), rtol=1e-6)
    # Ground truth and the learned map must share one density scale.
    from nerfcbf_drake.nerf import field

    s = torch.linspace(-0.2, 0.2, 41)
    np.testing.assert_allclose(
        b.sdf_to_density(s).numpy(), field.sdf_to_density(s, beta).numpy(), rtol=1e-5
    )
    from nerfcbf_drake.nerf.build import build_field_config

    built = build_field_config()  # The shipped map's field, and any map build_room1_map makes.
    assert (built.beta, built.truncation) == (beta, b.DENSITY_TRUNCATION)


def test_grid_density_matches_analytic_wall_and_has_gradients():
    density = wall_density()
    rng = np.random.default_rng(0)
    pts = np.column_stack(
        [rng.uniform(2.8, WALL_X, 200), rng.uniform(-0.5, 0.5, 200), np.full(200, Z)]
    )
    trunc = b.DENSITY_TRUNCATION
    expected = b.sdf_to_density(np.clip(WALL_X - pts[:, 0], -trunc, trunc))
    np.testing.assert_allclose(density.density(pts), expected, rtol=1e-3, atol=1e-3)
    # Outside the grid reads as free space (truncation).
    np.testing.assert_allclose(density.sdf(np.array([[50.0, 0.0, 0.0]])), [trunc], atol=1e-6)
    p = torch.tensor([[WALL_X - 0.02, 0.0, Z]], requires_grad=True)
    density.density(p).sum().backward()
    assert p.grad[0, 0] > 0  # Density rises towards the wall.


@pytest.mark.slow
def test_ground_truth_density_of_a_box_room(tmp_path):
    from conftest import write_box_room

    from nerfcbf_drake.scenes.scene import load_scene

    scene = load_scene(
        write_box_room(tmp_path / "room.obj", lo=(-1.0, -1.0, 0.0), hi=(1.0, 1.0, 2.0))
    )
    density = b.ground_truth_density(scene, z_center=1.0, voxel=0.01, cache_dir=tmp_path)
    pts = np.array([[0.9, 0.0, 1.0], [0.97, 0.5, 1.02], [0.0, 0.0, 1.0], [-0.95, 0.3, 0.98]])
    expected_sdf = np.minimum([0.1, 0.03, 1.0, 0.05], b.DENSITY_TRUNCATION)
    np.testing.assert_allclose(density.sdf(pts), expected_sdf, atol=2e-3)
    np.testing.assert_allclose(
        density.density(pts), b.sdf_to_density(expected_sdf), rtol=0.1, atol=1e-4
    )
    assert list(tmp_path.glob("gt_sdf_*.npz"))  # Cached...
    again = b.ground_truth_density(scene, z_center=1.0, voxel=0.01, cache_dir=tmp_path)
    np.testing.assert_array_equal(again.sdf(pts), density.sdf(pts))  # ...and read back.


# -- density CBF ---------------------------------------------------------------------------


def make_density_filter(d_c):
    model = make_model("single")
    predictor = WallPredictor(WALL_X)
    system = b.DensityCbfFilter(model, predictor, wall_density(), CbfConfig(d_c=d_c, alpha=0.5))
    return system, predictor, model


def test_density_cbf_barrier_is_d_c_plus_density():
    system, predictor, model = make_density_filter(-30.0)
    check_ports(system, model)
    state = np.array([WALL_X - 0.02, 0.0, Z, 0.0])
    _, d = step_system(system, predictor, state, [0.0, 0.0, 0.0])
    np.testing.assert_allclose(d["h"], -30.0 + b.density_at_distance(0.02), rtol=1e-3)
    np.testing.assert_allclose(d["min_depth"], 0.02, atol=1e-5)  # The image, as a diagnostic.
    cbf = system.cbf
    commands = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    next_x = WALL_X - 0.02 + commands[:, 0] * 0.1
    np.testing.assert_allclose(
        cbf.predict_barrier(state, commands), -30.0 + b.sdf_to_density(WALL_X - next_x), rtol=1e-3
    )


def test_density_cbf_driving_into_a_wall_keeps_h_nonpositive_but_the_body_hits():
    """The paper's d_c = -30 against an analytic wall, 1 m/s straight at it.

    Mechanics asserted: h <= 0 is kept invariant and every step is certified (or flagged). What
    happens: the zero level of h sits where sigma = 30, ~4 mm from the surface, so the robot's
    centre stops a few millimetres from the wall and its 5 cm body overlaps it.
    """
    system, predictor, model = make_density_filter(-30.0)
    state = np.array([WALL_X - 0.5, 0.0, Z, 0.0])
    hs = []
    for _ in range(15):
        u, d = step_system(system, predictor, state, [1.0, 0.0, 0.0])
        assert d["infeasible"] == 0.0
        assert d["h_next"] <= 0.5 * d["h"] + 1e-9
        hs.append(d["h"])
        state = model.step(state, u[None], 0.1)[0]
    distance = WALL_X - state[0]
    assert max(hs) <= 0.0
    assert b.distance_at_density(30.0) - 1e-3 <= distance < BODY_RADIUS


# -- A* and NeRF-Navigation -------------------------------------------------------------


def block_density():
    """A 0.4 x 0.4 m block centred at (1, 0): density of its box SDF."""

    def sdf(p):
        q = np.abs(p[:, :2] - [1.0, 0.0]) - 0.2
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        return outside + np.minimum(q.max(axis=1), 0.0)

    return b.GridDensity.from_function(sdf, lo=(-0.5, -1.0, -0.05), hi=(2.5, 1.0, 0.05), voxel=0.02)


def test_astar_goes_around_an_occupied_block():
    grid = b.OccupancyGrid(
        block_density(), (-0.5, -1.0), (2.5, 1.0), 0.0, cell=0.05, threshold=1.0, inflate=0.05
    )
    start, goal = grid.cell_of((0.0, 0.0)), grid.cell_of((2.0, 0.0))
    straight = [grid.cell_of((x, 0.0)) for x in np.linspace(0.0, 2.0, 41)]
    assert any(not grid.free(c) for c in straight)  # The straight line is blocked...
    path = b.astar(grid, start, goal)
    assert path[0] == start and path[-1] == goal
    assert all(grid.free(c) for c in path)  # ...the path is not.
    steps = np.diff(np.array(path), axis=0)
    assert np.all(np.abs(steps).max(axis=1) == 1)  # 8-connected.
    assert len(path) > len(set(straight))


def test_astar_to_an_occupied_goal_stops_at_the_nearest_reachable_cell():
    grid = b.OccupancyGrid(
        block_density(), (-0.5, -1.0), (2.5, 1.0), 0.0, cell=0.05, threshold=1.0, inflate=0.05
    )
    path = b.astar(grid, grid.cell_of((0.0, 0.0)), grid.cell_of((1.0, 0.0)))  # Inside.
    assert all(grid.free(c) for c in path)
    goal = np.array([1.0, 0.0])
    free = np.argwhere(~grid.occupied)  # (j, i) rows; every free cell is reachable here.
    nearest = min(np.linalg.norm(grid.centre((i, j)) - goal) for j, i in free)
    assert np.linalg.norm(grid.centre(path[-1]) - goal) <= nearest + 1e-9
    assert 0.2 < nearest < 0.4  # Just outside the inflated block.


def make_planner(dynamics="single", **overrides):
    model = make_model(dynamics)
    config = b.NerfNavConfig(horizon_s=1.0, first_iterations=60, replan_iterations=10, **overrides)
    bounds = ((-1.0, -1.0), (WALL_X + 0.3, 1.0))
    return b.NerfNavigationPlanner(model, wall_density(), config, bounds), model


@pytest.mark.parametrize("dynamics", ["single", "double"])
def test_nerf_navigation_optimiser_lowers_the_cost_of_a_plan_into_the_wall(dynamics):
    planner, model = make_planner(dynamics)
    state = np.zeros(model.state_size)
    state[:3] = [WALL_X - 0.6, 0.0, Z]
    if dynamics == "double":
        state[4] = 1.0  # Already moving at the wall at 1 m/s.
    u0 = np.array([1.0, 0.0, 0.0])
    # The nominal held for 1 s drives through the wall: a large collision term.
    U0 = np.tile(u0, (planner.horizon, 1))
    U, history, collision, _ = planner.optimise(state, u0, U0, 80)
    with torch.no_grad():
        _, collision0, _ = planner.cost_terms(state, torch.tensor(U0, dtype=torch.float32), u0)
    assert len(history) == 81
    assert history[-1] < 0.5 * history[0]
    assert collision < 0.5 * float(collision0)
    assert np.all(
        np.linalg.norm(U[:, :2], axis=1)
        <= (model.limits.max_speed if dynamics == "single" else model.limits.max_acceleration)
        + 1e-6
    )


def test_nerf_navigation_astar_initialisation_stops_short_of_the_wall():
    planner, model = make_planner()
    state = np.array([WALL_X - 0.4, 0.0, Z, 0.0])
    U, path = planner.astar_initialisation(state, np.array([1.0, 0.0, 0.0]))
    positions = state[0] + np.cumsum(U[:, 0]) * 0.1
    assert np.all(positions < WALL_X - BODY_RADIUS)  # Never into the inflated wall.
    assert all(planner.grid.free(planner.grid.cell_of(p)) for p in path)


def test_nerf_navigation_controller_ports_and_a_receding_horizon():
    planner, model = make_planner()
    predictor = WallPredictor(WALL_X)
    system = b.NerfNavigationController(model, planner, predictor.camera_config, CbfConfig())
    check_ports(system, model)
    state = np.array([WALL_X - 1.5, 0.0, Z, 0.0])
    u, d = step_system(system, predictor, state, [1.0, 0.0, 0.0])
    assert d["candidates"] == 60  # First plan (the step index 0 resets the plan).
    np.testing.assert_allclose(d["h"], 0.1 - 1.5, atol=1e-4)  # Visual barrier, diagnostic.
    np.testing.assert_allclose(d["intervention"], np.linalg.norm(u - [1.0, 0.0, 0.0]))
    assert np.isnan(d["h_next"]) and d["compute_ms"] > 0
    assert len(planner.history) == 1
    # A later replan warm-starts with the replan budget.
    command, info = planner.plan(model.step(state, u[None], 0.1)[0], np.array([1.0, 0, 0]))
    assert info.iterations == 10 and np.all(np.isfinite(command))


def test_density_for_uses_the_maps_own_differentiable_density():
    from nerfcbf_drake.nerf.field import SdfGridField

    class FakeMapPredictor:  # Shaped like nerf.predictor.NerfPredictor: predictor.map.field.
        pass

    field_obj = SdfGridField(np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 1.0]))
    with torch.no_grad():
        field_obj.sdf.fill_(0.02)
    predictor = FakeMapPredictor()
    predictor.map = FakeMapPredictor()
    predictor.map.field = field_obj
    density = b.density_for(predictor, scene=None, z_center=0.0)
    assert isinstance(density, b.FieldDensity)
    sigma = density.density(np.zeros((4, 3)))
    np.testing.assert_allclose(sigma, b.sdf_to_density(np.full(4, 0.02), density.beta), rtol=1e-5)
    # Torch queries are differentiable in the points, on a frozen copy of the grid, so a
    # mapping thread may update the field in place meanwhile.
    density.freeze()
    p = torch.tensor([[0.01, 0.0, 0.0], [0.3, 0.2, 0.0]], requires_grad=True)
    out = density.density(p)
    assert isinstance(out, torch.Tensor)
    with torch.no_grad():
        field_obj.sdf.add_(0.05)  # What online mapping does between two queries.
    out.sum().backward()  # Would raise "modified by an inplace operation" without the copy.
    assert p.grad is not None and torch.all(torch.isfinite(p.grad))
    np.testing.assert_allclose(out.detach().numpy(), sigma[:2], rtol=1e-5)  # The frozen grid.
    with pytest.raises(ValueError, match="exposes no density"):
        b.density_for(object(), scene=None, z_center=0.0)


def test_density_on_a_map_on_blocks_reads_a_frozen_copy_of_its_grid():
    from nerfcbf_drake.nerf.block_field import BlockSdfField
    from nerfcbf_drake.nerf.blocks import BlockGrid
    from nerfcbf_drake.nerf.field import FieldConfig

    config = FieldConfig(voxel_size=0.1, truncation=0.3)
    sdf = torch.full((16, 16, 16), 0.02)
    grid = BlockGrid.from_dense(
        sdf,
        torch.ones_like(sdf, dtype=torch.bool),
        torch.zeros(3),
        config.voxel_size,
        config.truncation,
    )
    field_obj = BlockSdfField(grid, config)

    class FakeMapPredictor:
        pass

    predictor = FakeMapPredictor()
    predictor.map = FakeMapPredictor()
    predictor.map.field = field_obj
    density = b.density_for(predictor, scene=None, z_center=0.0)
    density.freeze()
    p = torch.tensor([[0.5, 0.5, 0.5], [0.7, 0.6, 0.4]], requires_grad=True)
    out = density.density(p)
    with torch.no_grad():
        field_obj.sdf.add_(0.05)  # Online mapping trains the pool meanwhile.
    out.sum().backward()
    assert p.grad is not None and torch.all(torch.isfinite(p.grad))
    np.testing.assert_allclose(
        out.detach().numpy(), b.sdf_to_density(np.full(2, 0.02), density.beta), rtol=1e-5
    )
    density.freeze()  # The next plan sees the trained pool.
    np.testing.assert_allclose(
        density.density(p).detach().numpy(),
        b.sdf_to_density(np.full(2, 0.07), density.beta),
        rtol=1e-5,
    )


@pytest.mark.slow
def test_baselines_import_without_the_map_builder():
    # The density constants come from nerf.field; importing the baselines must not pull in
    # nerf.build (which imports the evaluation and rendering stack).
    import subprocess
    import sys

    code = (
        "import sys; import nerfcbf_drake.baselines as b; "
        "assert 'nerfcbf_drake.nerf.build' not in sys.modules, 'nerf.build imported'; "
        "print(b.DENSITY_BETA, b.DENSITY_TRUNCATION)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout.split()
    from nerfcbf_drake.nerf.build import build_field_config

    assert [float(v) for v in out] == [build_field_config().beta, build_field_config().truncation]


def test_nerf_navigation_rollout_of_the_dubins_car_matches_the_model():
    # The torch rollout dispatches on the model's capabilities (no sideways command).
    model = make_model("dubins")
    U = np.tile([1.0, 0.5], (5, 1))
    x0 = np.array([0.0, 0.0, 0.2, 0.3])
    positions, yaws, speed = b.rollout_torch(model, x0, torch.tensor(U, dtype=torch.float32), 0.1)
    states, expected = x0[None], []
    for u in U:
        states = model.step(states, u[None], 0.1)
        expected.append(states[0])
    expected = np.array(expected)
    np.testing.assert_allclose(yaws.numpy(), expected[:, 3], atol=1e-6)
    # Straight segments along each step's start heading (the documented approximation).
    start_yaw = np.concatenate([[x0[3]], expected[:-1, 3]])
    straight = x0[:2] + np.cumsum(0.1 * np.stack([np.cos(start_yaw), np.sin(start_yaw)], 1), 0)
    np.testing.assert_allclose(positions.numpy()[:, :2], straight, atol=1e-5)
    np.testing.assert_allclose(positions.numpy()[:, :2], expected[:, :2], atol=0.02)
    np.testing.assert_allclose(speed.numpy(), 1.0, atol=1e-6)
