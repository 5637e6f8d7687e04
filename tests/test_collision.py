"""Swept-path collision: exact segment distances, a thin wall tunnelled between two ticks, and
the same verdict through `compute_metrics` and a closed-loop episode."""

import numpy as np
import pytest

from nerfcbf_drake.evaluation.collision import (
    segment_mesh_distances,
    segment_segment_distances,
    surface_crossings,
    swept_check,
)
from nerfcbf_drake.robots.plants import BODY_RADIUS
from nerfcbf_drake.scenes.mesh_distance import MeshDistance


def _box(lo, hi):
    corners = np.array(
        [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])],
        dtype=float,
    )
    tris = np.array(
        [
            [0, 1, 3],
            [0, 3, 2],
            [4, 6, 7],
            [4, 7, 5],
            [0, 4, 5],
            [0, 5, 1],
            [2, 3, 7],
            [2, 7, 6],
            [0, 2, 6],
            [0, 6, 4],
            [1, 5, 7],
            [1, 7, 3],
        ]
    )
    return corners, tris


def _thin_wall(thickness=0.02, x=1.0):
    """A 2 cm thick wall, x in [x, x + thickness], spanning y, z in [-2, 2] x [0, 3]."""
    return MeshDistance(*_box((x, -2.0, 0.0), (x + thickness, 2.0, 3.0)))


def _sampled_distance(mesh, p0, p1, samples=4001):
    """Reference: exact point distances densely along the segment (an upper bound within half
    the sample spacing of the true distance, by the Lipschitz property of distance)."""
    s = np.linspace(0.0, 1.0, samples)[:, None]
    points = np.repeat(p0 + s * (p1 - p0), len(mesh.triangles), axis=0)
    tri = np.tile(np.arange(len(mesh.triangles)), samples)
    return np.sqrt(mesh.squared_distances_to_triangles(points, tri).min())


def test_segment_segment_distances_match_closed_forms():
    p0 = np.array([[0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [1, 1, 1]], float)
    p1 = np.array([[1, 0, 0], [1, 0, 0], [1, 0, 0], [0, 0, 0], [1, 1, 1]], float)
    q0 = np.array([[0.5, -1, 1], [2, 0, 0], [0, 1, 0], [0, 1, 0], [0, 0, 0]], float)
    q1 = np.array([[0.5, 1, 1], [3, 0, 0], [1, 1, 0], [1, 1, 0], [0, 0, 0]], float)
    # Skew crossing 1 apart; collinear with a gap of 1; parallel 1 apart; point to segment;
    # point to point.
    np.testing.assert_allclose(
        segment_segment_distances(p0, p1, q0, q1), [1.0, 1.0, 1.0, 1.0, np.sqrt(3.0)], atol=1e-12
    )


@pytest.mark.parametrize("seed", [0, 1])
def test_segment_mesh_distance_matches_dense_sampling(seed):
    rng = np.random.default_rng(seed)
    mesh = MeshDistance(*_box((-0.5, -0.3, -0.2), (0.4, 0.6, 0.3)))
    p0 = rng.uniform(-1.5, 1.5, size=(40, 3))
    p1 = p0 + rng.normal(0.0, 0.6, size=(40, 3))
    exact = segment_mesh_distances(mesh, p0, p1)
    for k in range(len(p0)):
        reference = _sampled_distance(mesh, p0[k], p1[k])
        spacing = np.linalg.norm(p1[k] - p0[k]) / 4000
        assert reference - 0.5 * spacing - 1e-9 <= exact[k] <= reference + 1e-9


def test_cutoff_keeps_exactness_below_it_and_bounds_above():
    mesh = _thin_wall()
    p0 = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    p1 = np.array([[0.5, 1.0, 1.0], [0.9, 0.0, 1.0]])  # 0.5 and 0.1 m from the wall at x = 1.
    d = segment_mesh_distances(mesh, p0, p1, cutoff=0.2)
    assert d[0] >= 0.2
    np.testing.assert_allclose(d[1], 0.1, atol=1e-12)


def test_tunnelling_through_a_2cm_wall_between_two_ticks_collides():
    mesh = _thin_wall()
    # 10 Hz ticks at 2 m/s: 0.2 m apart, jumping the wall x in [1.0, 1.02] between two ticks,
    # each tick 0.09 m from it (farther than the body radius).
    x = np.array([0.51, 0.71, 0.91, 1.11, 1.31])
    positions = np.stack([x, np.zeros(5), np.ones(5)], axis=1)
    check = swept_check(mesh, positions)
    assert check.tick_min_clearance > 0.0  # A tick-only judge would miss it.
    assert check.collided
    assert check.first_collision_index == 2
    np.testing.assert_allclose(check.min_clearance, -BODY_RADIUS, atol=1e-12)


def test_near_miss_passing_the_wall_end_does_not_collide():
    mesh = _thin_wall()
    # Passes the wall's end (y = 2) at 6 cm, 1 cm beyond the body radius, between two ticks.
    y = 2.0 + BODY_RADIUS + 0.01
    positions = np.array([[0.71, y, 1.0], [0.91, y, 1.0], [1.11, y, 1.0], [1.31, y, 1.0]])
    check = swept_check(mesh, positions)
    assert not check.collided and check.first_collision_index == -1
    np.testing.assert_allclose(check.min_clearance, 0.01, atol=1e-12)
    # The same path 2 cm closer grazes the wall's end edge.
    graze = swept_check(mesh, positions - [0.0, 0.02, 0.0])
    assert graze.collided
    np.testing.assert_allclose(graze.min_clearance, -0.01, atol=1e-12)


def test_surface_crossings_are_the_segments_through_a_wall():
    mesh = MeshDistance(*_box((-3.0, -2.0, 0.0), (3.0, 2.0, 2.5)))  # A closed box room.
    positions = np.array(
        [
            [2.0, 0.0, 1.0],
            [2.99, 0.0, 1.0],  # Up to 1 cm before the wall x = 3: no crossing.
            [3.05, 0.0, 1.0],  # Through it.
            [2.9, 1.9, 1.0],  # Back in through it.
            [2.9, 2.1, 1.0],  # Out through the wall y = 2.
            [2.9, 2.1, 1.0],  # Standing still.
        ]
    )
    crossed = surface_crossings(mesh, positions)
    np.testing.assert_array_equal(crossed, [False, True, True, True, False])
    # Each crossing is a swept collision with the centre on the surface; the near miss is not.
    d = segment_mesh_distances(mesh, positions[:-1], positions[1:])
    np.testing.assert_allclose(d[crossed], 0.0, atol=1e-12)
    np.testing.assert_allclose(d[0], 0.01, atol=1e-12)
    assert surface_crossings(mesh, positions[:1]).shape == (0,)
    with pytest.raises(ValueError, match="positions"):
        surface_crossings(mesh, np.zeros((2, 2)))


def test_one_state_and_bad_shapes():
    mesh = _thin_wall()
    assert swept_check(mesh, [[0.97, 0.0, 1.0]]).collided
    assert not swept_check(mesh, [[0.5, 0.0, 1.0]]).collided
    with pytest.raises(ValueError, match="positions"):
        swept_check(mesh, np.zeros((0, 3)))


def test_compute_metrics_reports_the_swept_collision():
    from nerfcbf_drake.evaluation.metrics import compute_metrics

    mesh = _thin_wall()
    x = np.array([0.51, 0.71, 0.91, 1.11, 1.31])
    n = len(x)
    d = mesh.distance(np.stack([x, np.zeros(n), np.ones(n)], axis=1))
    table = {
        "t": np.arange(n) * 0.1,
        "x": x,
        "y": np.zeros(n),
        "z": np.ones(n),
        "est_x": x,
        "est_y": np.zeros(n),
        "est_z": np.ones(n),
        "intervention": np.zeros(n),
        "intervened": np.zeros(n),
        "infeasible": np.zeros(n),
        "compute_ms": np.ones(n),
        "candidates": np.ones(n),
        "true_min_depth": d,
        "true_clearance": d - BODY_RADIUS,
    }
    m = compute_metrics(table, mesh)
    assert m["collided"] is True
    np.testing.assert_allclose(m["first_collision_t"], 0.2)
    np.testing.assert_allclose(m["min_true_clearance_m"], -BODY_RADIUS, atol=1e-12)
    assert m["tick_min_true_clearance_m"] > 0.0
