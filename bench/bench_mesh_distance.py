"""Benchmark: exact point-to-mesh distance (ground-truth clearance) against brute force.

    python bench/bench_mesh_distance.py [--triangles 50000] [--queries 200]

Builds a room-sized mesh of random spheres inside a box (the shape of a furnished room) and
times single-point queries of `MeshDistance` against a brute-force pass over every triangle in
the same run; reports medians and the ratio.
"""

import argparse
import time

import numpy as np

from nerfcbf_drake.scenes.mesh_distance import MeshDistance
from nerfcbf_drake.scenes.scene import load_scene


def sphere_room(n_triangles, rng):
    lo, hi = np.array([-5.403, -3.039, -1.408]), np.array([1.244, 2.689, 1.345])
    lat, lon = np.meshgrid(
        np.linspace(0, np.pi, 10), np.linspace(0, 2 * np.pi, 20, endpoint=False), indexing="ij"
    )
    unit = np.stack([np.sin(lat) * np.cos(lon), np.sin(lat) * np.sin(lon), np.cos(lat)], -1)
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
    vertices, triangles, count = [], [], 0
    while count == 0 or sum(len(t) for t in triangles) < n_triangles:
        centre = lo + rng.random(3) * (hi - lo)
        v = unit.reshape(-1, 3) * (0.05 + 0.3 * rng.random()) + centre
        vertices.append(v)
        triangles.append(tris + count)
        count += len(v)
    return np.vstack(vertices), np.vstack(triangles), lo, hi


def median_ms(fn, points):
    samples = []
    for p in points:
        start = time.perf_counter()
        fn(p[None])
        samples.append(1e3 * (time.perf_counter() - start))
    return float(np.median(samples))


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    p.add_argument("--triangles", type=int, default=50_000)
    p.add_argument("--queries", type=int, default=200)
    args = p.parse_args()
    rng = np.random.default_rng(0)
    room1 = load_scene()
    cases = [
        ("room1 stand-in", room1.vertices, room1.triangles, *room1.bounds),
        ("sphere room", *sphere_room(args.triangles, rng)),
    ]
    print(f"{'mesh':<16}{'triangles':>10}{'grid ms':>10}{'brute ms':>10}{'speed-up':>10}")
    for name, vertices, triangles, lo, hi in cases:
        md = MeshDistance(vertices, triangles)
        points = lo + rng.random((args.queries, 3)) * (hi - lo)
        md.distance(points[:5])
        fast = median_ms(md.distance, points)
        brute = median_ms(md.brute_force_distance, points[: max(10, args.queries // 10)])
        print(f"{name:<16}{len(triangles):>10}{fast:>10.3f}{brute:>10.3f}{brute / fast:>10.1f}")


if __name__ == "__main__":
    main()
