"""Benchmark: the NeRF map's window following a straight drive (nerfcbf_drake/nerf/window.py).

Loads a built dense map, moves its window with a robot driven along a straight line
(`NerfMap.cover` of the box depth_max plus a truncation around it, as `NerfSlamCore.cover`
asks; no online mapping: what the archive keeps is the build's map), and reports each move's
time (the move itself and the commit that rebuilds the renderer) and the archive's memory per
m² of the scene surface it holds (the mesh's triangle area behind the window, along the
drive's axis).

    python bench/bench_map_window.py --scene long_hall.obj --map MAP.pt \
        --from 1 0 1 --to 32 0 1
"""

import argparse
import time

import numpy as np

from nerfcbf_drake.nerf.checkpoint import load_map
from nerfcbf_drake.nerf.window import MapWindow
from nerfcbf_drake.scenes.scene import load_scene


def surface_behind(scene, axis, limit, sign):
    """Triangle area (m²) below the plane x[axis] = limit (sign -1: above it), split
    linearly for triangles that cross it."""
    v = scene.vertices[scene.triangles] * sign
    limit = limit * sign
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    lo, hi = v[:, :, axis].min(1), v[:, :, axis].max(1)
    share = np.clip((limit - lo) / np.maximum(hi - lo, 1e-12), 0.0, 1.0)
    return float(np.sum(area * np.where(hi <= limit, 1.0, share)))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", required=True)
    p.add_argument("--map", required=True)
    p.add_argument("--from", dest="start", type=float, nargs=3, required=True)
    p.add_argument("--to", dest="end", type=float, nargs=3, required=True)
    p.add_argument("--step", type=float, default=0.5, help="metres between robot positions")
    p.add_argument("--depth-max", type=float, default=10.0)
    args = p.parse_args(argv)
    scene = load_scene(args.scene)
    nerf_map = load_map(args.map, scene=scene)
    nerf_map.renderer  # The first snapshot, as an episode has it.
    start, end = np.asarray(args.start), np.asarray(args.end)
    n = max(int(np.ceil(np.linalg.norm(end - start) / args.step)), 1)
    moves, commits = [], []
    reach = args.depth_max + nerf_map.field.config.truncation
    for s in np.linspace(0.0, 1.0, n + 1):
        t0 = time.perf_counter()
        position = start + s * (end - start)
        moved = nerf_map.cover(position - reach, position + reach)
        if moved is None:
            continue
        t1 = time.perf_counter()
        nerf_map.commit()
        moves.append(t1 - t0)
        commits.append(time.perf_counter() - t1)
    window = nerf_map.grower
    if not isinstance(window, MapWindow):
        print(f"{args.map} is not a dense map: it grows its grid, no window moves")
        return 2
    if not window.moves:
        print("the window never moved (no closed face within reach along the drive)")
        return 0
    lo, hi = nerf_map.field.bounds()
    axis = int(np.argmax(np.abs(end - start)))
    sign = 1.0 if end[axis] >= start[axis] else -1.0
    area = surface_behind(scene, axis, lo[axis] if sign > 0 else hi[axis], sign)
    print(
        f"map grid {nerf_map.field.grid_shape} at {100 * nerf_map.field.config.voxel_size:.0f}"
        f" cm; {window.moves} moves, move {1e3 * np.min(moves):.0f}-{1e3 * np.max(moves):.0f}"
        f" ms, commit {1e3 * np.min(commits):.0f}-{1e3 * np.max(commits):.0f} ms"
    )
    for name, archive in (("SDF", window.sdf_archive), ("colour", window.color_archive)):
        print(
            f"{name} archive: {len(archive.blocks)} blocks stored, {len(archive.free)} free, "
            f"{archive.nbytes / 1e6:.2f} MB, {archive.nbytes / max(area, 1e-9) / 1e3:.1f} kB "
            f"per m² of the {area:.1f} m² of surface behind the window"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
