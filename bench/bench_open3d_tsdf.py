"""Benchmark: Open3D's VoxelBlockGrid (hashed 8^3 voxel blocks, CPU) against our dense TSDF
fusion and renderer, on the same Room1 scan frames (to measure it against ours
and use it if it serves).

    python bench/bench_open3d_tsdf.py [--frames 600] [--views 48] [--json out.json]

Needs `pip install open3d-cpu` (not a dependency of the package; the script says so and exits
when it is missing).

Both sides get the same depth frames: Drake renders of the Room1 build's scan poses (every
k-th of the 3504, 240x136, the scan camera), with the built map's grid (4 cm voxels, 12 cm
truncation, max weight 64). Measured, in one process:

  * fusion: wall ms per frame. Ours: `nerf.train.fuse_frames` (the C kernel, dense grid over
    the room). Open3D: `compute_unique_block_coordinates` + `integrate` (TSDF and weight,
    float32, block resolution 8, truncation 3 voxels). Open3D runs its own threads; ours is
    single-threaded, so the ratio is per process, not per core (the script prints both
    thread settings);
  * memory of the fused grid: ours the dense SDF + weights (8 bytes a vertex); Open3D its
    allocated blocks x 8^3 x 8 bytes;
  * rendering the fused map at held-out views (`nerf.calibration.query_poses` at the robot's
    height, the CBF camera 120x68): wall ms per image (ours: the C renderer of `NerfMap`,
    one thread; Open3D: `ray_cast` depth), and depth error against Drake's true depth over
    pixels where both have a return: mean |error|, holes (true return, no map return) and
    the per-view min-depth error p95 (what the safety filter reads).

This compares fusion and ray casting only: the product's map is then refined by volume
rendering (the learned field stays ours); the fused stage is what both libraries produce.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from nerfcbf_drake.nerf.build import build_field_config, robot_heights  # noqa: E402
from nerfcbf_drake.nerf.calibration import query_poses  # noqa: E402
from nerfcbf_drake.nerf.field import SdfGridField  # noqa: E402
from nerfcbf_drake.nerf.map import NerfMap  # noqa: E402
from nerfcbf_drake.nerf.scan import ScanConfig, plan_scan_poses, scan_camera_config  # noqa: E402
from nerfcbf_drake.nerf.train import fuse_frames  # noqa: E402
from nerfcbf_drake.scenes.scene import load_scene  # noqa: E402
from nerfcbf_drake.sensing.camera import cbf_camera_config  # noqa: E402
from nerfcbf_drake.sensing.drake_render import SceneRenderer  # noqa: E402

MAX_WEIGHT = 64.0


def o3d_intrinsic(o3c, cam):
    # Drake's pixel centres sit at integer + 0.5 relative to (cx, cy); Open3D's at integers.
    return o3c.Tensor(
        [[cam.fx, 0.0, cam.cx - 0.5], [0.0, cam.fy, cam.cy - 0.5], [0.0, 0.0, 1.0]], o3c.float64
    )


def depth_errors(maps, truth, depth_max):
    """Mean |error| over pixels where both return, hole fraction, per-view min-depth errors."""
    errors, holes, min_errors = [], [], []
    for m, t in zip(maps, truth):
        t_ok = np.isfinite(t) & (t > 0) & (t < depth_max)
        m_ok = np.isfinite(m) & (m > 0)
        both = t_ok & m_ok
        errors.append(np.abs(m[both] - t[both]))
        holes.append(np.mean(t_ok & ~m_ok) / max(np.mean(t_ok), 1e-9))
        t_min = np.min(np.where(t_ok, t, depth_max))
        m_min = np.min(np.where(m_ok, m, depth_max))
        min_errors.append(abs(m_min - t_min))
    errors = np.concatenate(errors)
    return {
        "depth_mae_cm": 100 * float(errors.mean()),
        "hole_fraction": float(np.mean(holes)),
        "min_depth_err_p95_cm": 100 * float(np.percentile(min_errors, 95)),
        "min_depth_err_max_cm": 100 * float(np.max(min_errors)),
    }


def raycast_child(grid_file, views_file, out_file):
    """Open3D's depth ray cast of the saved grid at the saved views (the child process)."""
    import open3d as o3d
    import open3d.core as o3c

    cam = cbf_camera_config()
    vbg = o3d.t.geometry.VoxelBlockGrid.load(grid_file)
    K = o3d_intrinsic(o3c, cam)
    keys = vbg.hashmap().key_tensor()
    images = []
    t0 = time.perf_counter()
    for X in np.load(views_file):
        result = vbg.ray_cast(
            block_coords=keys,
            intrinsic=K,
            extrinsic=o3c.Tensor(np.linalg.inv(X), o3c.float64),
            width=cam.width,
            height=cam.height,
            render_attributes=["depth"],
            depth_scale=1.0,
            depth_min=cam.depth_min,
            depth_max=cam.depth_max,
            weight_threshold=1.0,
            range_map_down_factor=8,
        )
        images.append(result["depth"].numpy()[:, :, 0])
    ms = 1e3 * (time.perf_counter() - t0) / len(images)
    images = np.stack(images)
    np.save(out_file, np.where(images > 0, images, np.inf))
    (Path(out_file).parent / "ms.txt").write_text(str(ms))
    return 0


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=600, help="scan frames fused (every k-th)")
    p.add_argument("--views", type=int, default=48, help="held-out views rendered")
    p.add_argument("--json", help="write the numbers here")
    p.add_argument(
        "--raycast-timeout",
        type=float,
        default=120.0,
        help="seconds Open3D's ray cast of all views may take",
    )
    p.add_argument("--raycast-child", nargs=3, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.raycast_child:
        return raycast_child(*args.raycast_child)
    try:
        import open3d as o3d
        import open3d.core as o3c
    except ImportError:
        print("open3d is not installed: pip install open3d-cpu (the comparison needs it)")
        return 2
    torch.set_num_threads(1)
    print(
        f"load average {os.getloadavg()}, open3d {o3d.__version__}, "
        f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}"
    )
    scene = load_scene()
    scan_cam, cbf_cam = scan_camera_config(), cbf_camera_config()
    poses = plan_scan_poses(scene, ScanConfig(), 0, robot_heights(scene))
    step = max(1, len(poses) // args.frames)
    poses = poses[::step][: args.frames]
    depths = SceneRenderer(scene, scan_cam).render_depth(poses)
    print("rendered", flush=True)
    print(f"{len(poses)} frames of {scan_cam.width}x{scan_cam.height} (every {step}th scan pose)")
    config = build_field_config()

    # Ours: the dense grid and the C fusion kernel.
    field = SdfGridField(*scene.bounds, config)
    t0 = time.perf_counter()
    weights = fuse_frames(
        field, torch.from_numpy(depths), torch.from_numpy(poses), scan_cam, max_weight=MAX_WEIGHT
    )
    ours_fuse_ms = 1e3 * (time.perf_counter() - t0) / len(poses)
    ours_bytes = 8 * field.sdf.numel()
    ours_map = NerfMap(field, observed=(weights > 0).reshape(field.sdf.shape[2:]))
    print(f"ours fused: {ours_fuse_ms:.2f} ms/frame", flush=True)

    # Open3D: hashed voxel blocks.
    device = o3c.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"),
        attr_dtypes=(o3c.float32, o3c.float32),
        attr_channels=((1), (1)),
        voxel_size=config.voxel_size,
        block_resolution=8,
        block_count=100000,
        device=device,
    )
    trunc_voxels = config.truncation / config.voxel_size
    K_scan = o3d_intrinsic(o3c, scan_cam)
    frames = []
    for depth, X in zip(depths, poses):
        d = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
        frames.append(
            (o3d.t.geometry.Image(o3c.Tensor(d)), o3c.Tensor(np.linalg.inv(X), o3c.float64))
        )
    t0 = time.perf_counter()
    for image, extrinsic in frames:
        coords = vbg.compute_unique_block_coordinates(
            image,
            K_scan,
            extrinsic,
            depth_scale=1.0,
            depth_max=scan_cam.depth_max,
            trunc_voxel_multiplier=trunc_voxels,
        )
        vbg.integrate(
            coords,
            image,
            K_scan,
            extrinsic,
            depth_scale=1.0,
            depth_max=scan_cam.depth_max,
            trunc_voxel_multiplier=trunc_voxels,
        )
    o3d_fuse_ms = 1e3 * (time.perf_counter() - t0) / len(poses)
    blocks = int(vbg.hashmap().size())
    o3d_bytes = blocks * 8**3 * 8

    # Rendering at held-out views.
    height = robot_heights(scene)[0]
    views = query_poses(scene, args.views, height, seed=777)
    truth = SceneRenderer(scene, cbf_cam).render_depth(views)
    ours_map.render_depth(views[:2], cbf_cam, num_threads=1)  # Warm up the snapshot.
    t0 = time.perf_counter()
    ours_images = ours_map.render_depth(views, cbf_cam, num_threads=1)
    ours_render_ms = 1e3 * (time.perf_counter() - t0) / len(views)
    # Open3D's ray cast runs in a child process with a time limit: on these CPUs it hung
    # (isl-org/Open3D#6821, open), and a hung bench reports nothing.
    with tempfile.TemporaryDirectory() as tmp:
        grid_file, views_file, out_file = (
            Path(tmp) / n for n in ("vbg.npz", "views.npy", "depth.npy")
        )
        vbg.save(str(grid_file))
        np.save(views_file, views)
        try:
            subprocess.run(
                [
                    sys.executable,
                    __file__,
                    "--raycast-child",
                    str(grid_file),
                    str(views_file),
                    str(out_file),
                ],
                check=True,
                timeout=args.raycast_timeout,
            )
            o3d_images, o3d_render_ms = np.load(out_file), float((Path(tmp) / "ms.txt").read_text())
            o3d_render = {
                "render_ms_per_image": o3d_render_ms,
                **depth_errors(o3d_images, truth, cbf_cam.depth_max),
            }
        except subprocess.TimeoutExpired:
            o3d_render = {"render": f"ray_cast hung: no image in {args.raycast_timeout:g} s"}

    out = {
        "frames": len(poses),
        "views": len(views),
        "voxel_m": config.voxel_size,
        "ours": {
            "fuse_ms_per_frame": ours_fuse_ms,
            "grid_mb": ours_bytes / 2**20,
            "render_ms_per_image": ours_render_ms,
            **depth_errors(np.asarray(ours_images), truth, cbf_cam.depth_max),
        },
        "open3d": {
            "fuse_ms_per_frame": o3d_fuse_ms,
            "grid_mb": o3d_bytes / 2**20,
            "blocks": blocks,
            **o3d_render,
        },
        "load_after": os.getloadavg(),
    }
    print(json.dumps(out, indent=1))
    print(
        f"fusion: ours {ours_fuse_ms:.2f} ms/frame, Open3D {o3d_fuse_ms:.2f} ms/frame "
        f"(ours / Open3D {ours_fuse_ms / o3d_fuse_ms:.2f}); grid {ours_bytes / 2**20:.1f} MB "
        f"dense vs {o3d_bytes / 2**20:.1f} MB in {blocks} blocks; render ours "
        f"{ours_render_ms:.2f} ms per 120x68 image, Open3D "
        f"{o3d_render.get('render_ms_per_image', o3d_render.get('render'))}"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
