"""MeshDistance: exact against an independent brute force and analytic boxes; fast enough."""

import numpy as np
import pytest

from nerfcbf_drake.scenes.mesh_distance import MeshDistance


def _reference_to_triangle(points, a, b, c):
    """Point-triangle distances by minimising over the triangle's parametrisation, written
    independently of the module: interior by the normal equations, else the closest edge."""
    e0, e1 = b - a, c - a
    gram = np.array([[e0 @ e0, e0 @ e1], [e0 @ e1, e1 @ e1]])
    best = np.full(len(points), np.inf)
    if abs(np.linalg.det(gram)) > 1e-18:
        st = np.linalg.solve(gram, np.stack([(points - a) @ e0, (points - a) @ e1]))
        inside = (st[0] >= 0) & (st[1] >= 0) & (st.sum(axis=0) <= 1)
        foot = a + st[0][:, None] * e0 + st[1][:, None] * e1
        best = np.where(inside, np.linalg.norm(foot - points, axis=1), best)
    for p, q in ((a, b), (b, c), (c, a)):
        d = q - p
        t = np.zeros(len(points)) if d @ d == 0 else np.clip((points - p) @ d / (d @ d), 0, 1)
        best = np.minimum(best, np.linalg.norm(p + t[:, None] * d - points, axis=1))
    return best


def _reference(points, vertices, triangles):
    return np.min([_reference_to_triangle(points, *vertices[t]) for t in triangles], axis=0)


def _box_mesh(lo, hi):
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


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_soup_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    n_tris = 60
    centres = rng.uniform(-2, 2, (n_tris, 1, 3))
    vertices = (centres + rng.normal(scale=0.3, size=(n_tris, 3, 3))).reshape(-1, 3)
    triangles = np.arange(3 * n_tris).reshape(-1, 3)
    points = rng.uniform(-3, 3, (150, 3))
    md = MeshDistance(vertices, triangles)
    np.testing.assert_allclose(
        md.distance(points), _reference(points, vertices, triangles), rtol=0, atol=1e-9
    )
    np.testing.assert_allclose(
        md.brute_force_distance(points[:20]),
        _reference(points[:20], vertices, triangles),
        rtol=0,
        atol=1e-9,
    )


def test_small_cells_and_far_points_still_exact():
    rng = np.random.default_rng(5)
    vertices = rng.uniform(-1, 1, (90, 3))
    triangles = rng.integers(0, 90, (40, 3))
    md = MeshDistance(vertices, triangles, cell_size=0.08)  # Forces long searches.
    points = np.vstack([rng.uniform(-1.5, 1.5, (60, 3)), rng.normal(scale=30.0, size=(20, 3))])
    np.testing.assert_allclose(
        md.distance(points), _reference(points, vertices, triangles), rtol=0, atol=1e-9
    )


def test_box_faces_edges_corners_and_inside():
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([1.0, 2.0, 3.0])
    md = MeshDistance(*_box_mesh(lo, hi))
    cases = [
        ([0.5, 1.0, 3.4], 0.4),  # Above the top face.
        ([-0.25, 1.0, 1.5], 0.25),  # Beside a side face.
        ([1.3, 2.4, 1.5], 0.5),  # Off a vertical edge: hypot(0.3, 0.4).
        ([-0.1, -0.2, -0.2], 0.3),  # Off a corner: sqrt(0.01 + 0.04 + 0.04).
        ([0.5, 1.0, 1.5], 0.5),  # Inside: unsigned distance to the nearest face.
        ([0.2, 1.9, 2.5], 0.1),
        ([1.0, 2.0, 3.0], 0.0),  # On a corner.
    ]
    points = np.array([p for p, _ in cases])
    np.testing.assert_allclose(md.distance(points), [d for _, d in cases], rtol=0, atol=1e-12)


def test_degenerate_triangles():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 0, 0]], dtype=float)
    triangles = np.array([[0, 1, 2], [0, 3, 3]])  # A sliver and a point.
    md = MeshDistance(vertices, triangles)
    np.testing.assert_allclose(
        md.distance([[1.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [3, 0, 0]]), [1.0, 1.0, 1.0], atol=1e-12
    )


def test_shapes_and_validation():
    md = MeshDistance(*_box_mesh(np.zeros(3), np.ones(3)))
    assert md.distance([0.5, 0.5, 2.0]).shape == (1,)
    assert md.distance(np.zeros((0, 3))).shape == (0,)
    assert md.distance(np.zeros((7, 3))).dtype == np.float64
    with pytest.raises(ValueError, match="shape"):
        md.distance(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="NaN"):
        md.distance([np.nan, 0, 0])
    with pytest.raises(ValueError, match="triangles"):
        MeshDistance(np.zeros((3, 3)), np.zeros((0, 3), int))
    with pytest.raises(ValueError, match="out of range"):
        MeshDistance(np.zeros((3, 3)), np.array([[0, 1, 3]]))


def _room_like_mesh(n_spheres, rng):
    """Six walls of Replica room1's size plus `n_spheres` 400-triangle blobs inside."""
    lo, hi = np.array([-5.403, -3.039, -1.408]), np.array([1.244, 2.689, 1.345])
    vertices, triangles = [], []
    walls_v, walls_t = _box_mesh(lo, hi)
    vertices.append(walls_v)
    triangles.append(walls_t)
    count = len(walls_v)
    lon, lat = np.meshgrid(np.linspace(0, 2 * np.pi, 21)[:-1], np.linspace(-1.5, 1.5, 11))
    unit = np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], -1)
    rows, cols = lon.shape
    quads = [
        (
            j * cols + i,
            j * cols + (i + 1) % cols,
            (j + 1) * cols + (i + 1) % cols,
            (j + 1) * cols + i,
        )
        for j in range(rows - 1)
        for i in range(cols)
    ]
    tris = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    for _ in range(n_spheres):
        centre = lo + rng.random(3) * (hi - lo)
        v = unit.reshape(-1, 3) * (0.05 + 0.3 * rng.random()) + centre
        vertices.append(v)
        triangles.append(tris + count)
        count += len(v)
    return np.vstack(vertices), np.vstack(triangles), lo, hi


def test_exact_on_a_50k_triangle_room():
    rng = np.random.default_rng(0)
    vertices, triangles, lo, hi = _room_like_mesh(132, rng)
    assert 45_000 <= len(triangles) <= 55_000
    md = MeshDistance(vertices, triangles)
    points = lo + rng.random((25, 3)) * (hi - lo)
    np.testing.assert_allclose(
        md.distance(points), md.brute_force_distance(points), rtol=0, atol=1e-9
    )


def test_hollow_finely_tessellated_room_is_exact():
    """A scan-like room (walls of 4 cm triangles, nothing inside): points far from every wall
    are where a loose first bound would make the search slow."""
    lo, hi = np.array([-5.403, -3.039, -1.408]), np.array([1.244, 2.689, 1.345])
    vertices, triangles, count = [], [], 0
    for axis in range(3):
        a, b = [i for i in range(3) if i != axis]
        ua = np.linspace(lo[a], hi[a], int((hi[a] - lo[a]) / 0.04) + 1)
        ub = np.linspace(lo[b], hi[b], int((hi[b] - lo[b]) / 0.04) + 1)
        A, B = np.meshgrid(ua, ub, indexing="ij")
        idx = np.arange(A.size).reshape(A.shape)
        quads = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1)
        tris = np.concatenate([quads[..., [0, 1, 2]], quads[..., [0, 2, 3]]]).reshape(-1, 3)
        for side in (lo, hi):
            grid = np.zeros(A.shape + (3,))
            grid[..., a], grid[..., b], grid[..., axis] = A, B, side[axis]
            vertices.append(grid.reshape(-1, 3))
            triangles.append(tris + count)
            count += A.size
    md = MeshDistance(np.vstack(vertices), np.vstack(triangles))
    rng = np.random.default_rng(3)
    points = lo + (0.3 + 0.4 * rng.random((30, 3))) * (hi - lo)  # The room's middle.
    expected = np.minimum(points - lo, hi - points).min(axis=1)
    np.testing.assert_allclose(md.distance(points), expected, rtol=0, atol=1e-9)
