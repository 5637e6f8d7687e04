"""Builds the shipped Room1 map (or a map of any scene) and saves a versioned checkpoint.

    python -m diagrams.build_room1_map [--scene PATH] [--out FILE] [--minutes M] [--seed S]
                                       [--scan-radius M]
                                       [--exclude-box CX CY CZ SX SY SZ [YAW]] ...
                                       [--margin-delta D]
    python -m diagrams.build_room1_map --calibrate-only [--map FILE] [--margin-delta D]

Renders an exploration scan of the scene with Drake along a path planned from its free space,
fuses and refines the neural map with a progress bar and periodic held-out depth L1 (against
Drake's true depth), calibrates the map's min-depth margin (split conformal at level
1 - delta on views like the filter's queries, coverage reported on fresh views) and writes the
checkpoint (default: models/room1/room1_map.pt for the default scene, otherwise next to the
scene file).

`--exclude-box` (repeatable) leaves a world-frame box (centre, edge lengths in m, optional yaw
about z in rad) out of the build, as if the robot had never looked there: every scan pixel
whose ray enters it is no data (`nerf.scan.exclude_pixels`), and its vertices stay unobserved
(occupied for the filter until online mapping sees them). The boxes go into the metadata.

`--calibrate-only` recalibrates an existing map (default: the shipped one) without rebuilding
its field; a map saved before the observed grid existed first gets one, carved by re-rendering
its own scan (same scan config and seed as its build). The file is re-saved in place (or to
--out).
"""

import json
import sys
from pathlib import Path

import torch

from nerfcbf_drake.assets import room1_map_path
from nerfcbf_drake.cache import check_writable
from nerfcbf_drake.errors import ArgumentParser, OutputError, UserError, cli_main, one_line
from nerfcbf_drake.nerf.build import (
    BUILD_STORAGES,
    BuildConfig,
    build_map,
    calibrate_map,
    robot_heights,
    save_built_map,
    unobserve_boxes,
)
from nerfcbf_drake.nerf.checkpoint import load_map
from nerfcbf_drake.nerf.scan import ExcludeBox, exclude_pixels, plan_scan_poses, scan_camera_config
from nerfcbf_drake.options import Range, check_number
from nerfcbf_drake.scenes.scene import load_scene
from nerfcbf_drake.sensing.drake_render import SceneRenderer

DEFAULT_OUT = room1_map_path()
# (flag, range, integer): every number the build takes, checked before any work.
RANGES = (
    ("--minutes", "(0, 1e4]", False),
    ("--seed", "[0, 4294967296)", True),
    ("--threads", "[1, 1024]", True),
    ("--train-threads", "[0, 1024]", True),
    ("--voxel", "(0, 10]", False),
    ("--truncation", "(0, 10]", False),
    ("--beta", "(0, 10]", False),
    ("--margin-delta", "(0, 1)", False),
    ("--margin-confidence", "[0, 1)", False),
    ("--calibration-views", "[1, 100000]", True),
    ("--coverage-views", "[0, 100000]", True),
    ("--scan-radius", "[0, 1e4]", False),
    ("--max-frames", "[0, 10000000]", True),
    ("--memory-gib", "(0, 1e5]", False),
)


@cli_main
def main(argv=None):
    parser = ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scene", default=None, help="scene file (default: shipped Room1)")
    parser.add_argument("--out", default=None, help="checkpoint to write")
    parser.add_argument(
        "--minutes",
        type=float,
        default=BuildConfig.minutes,
        help="wall-clock budget of the whole build",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch / kernel threads (default: torch's choice, all cores)",
    )
    parser.add_argument(
        "--train-threads",
        type=int,
        default=0,
        help="torch threads during refinement (default: same as --threads)",
    )
    parser.add_argument(
        "--voxel",
        type=float,
        default=None,
        help="SDF grid spacing in meters (default: the build's, 4 cm)",
    )
    parser.add_argument(
        "--truncation",
        type=float,
        default=None,
        help="SDF truncation band, m (default 0.12; about 3 voxels suits "
        "tracking: its convergence basin ends where the SDF saturates)",
    )
    parser.add_argument(
        "--beta",
        type=float,
        default=None,
        help="logistic scale of the opacity in meters (default: the build's)",
    )
    parser.add_argument(
        "--margin-delta",
        dest="margin_delta",
        type=float,
        default=BuildConfig.margin_delta,
        help="risk level of the calibrated min-depth margin (default 0.01)",
    )
    parser.add_argument(
        "--margin-confidence",
        dest="margin_confidence",
        type=float,
        default=BuildConfig.margin_confidence,
        help="probability over calibration sets that the margin's risk is <= "
        "delta (default 0.95; 0: the marginal split-conformal rank)",
    )
    parser.add_argument(
        "--calibration-views",
        dest="calibration_views",
        type=int,
        default=BuildConfig.calibration_views,
    )
    parser.add_argument(
        "--coverage-views",
        dest="coverage_views",
        type=int,
        default=BuildConfig.coverage_views,
        help="fresh views the margin's coverage is reported on (0: none)",
    )
    parser.add_argument(
        "--calibrate-only",
        dest="calibrate_only",
        action="store_true",
        help="recalibrate an existing map (--map) instead of building one",
    )
    parser.add_argument(
        "--map", default=None, help="map to recalibrate with --calibrate-only (default: shipped)"
    )
    parser.add_argument(
        "--scan-radius",
        type=float,
        default=0.0,
        help="meters from the start the scan explores (default 0: the "
        "scene's diagonal, at most 15 m)",
    )
    parser.add_argument(
        "--max-frames",
        dest="max_frames",
        type=int,
        default=0,
        help="scan frames at most (default 0: what --memory-gib leaves after "
        "the grid; over it the viewpoint grid is planned coarser)",
    )
    parser.add_argument(
        "--memory-gib",
        dest="memory_gib",
        type=float,
        default=BuildConfig.memory_gib,
        help="memory the build sizes its grid and frames to (default 3.5; a "
        "region too large for the voxel size gets coarser voxels)",
    )
    parser.add_argument(
        "--exclude-box",
        dest="exclude_boxes",
        action="append",
        nargs="+",
        type=float,
        default=[],
        metavar="V",
        help="leave a box out of the build: CX CY CZ SX SY SZ [YAW] (world "
        "frame, m, rad; repeatable)",
    )
    parser.add_argument(
        "--map-storage",
        dest="map_storage",
        choices=BUILD_STORAGES,
        default="dense",
        help="what the map's SDF is stored in: one dense grid over the "
        "explored box (coarser voxels where it would not fit), or "
        "sparse voxel blocks near the observed surfaces at the "
        "configured voxel (SDF and colour; nerf.block_fusion)",
    )
    args = parser.parse_args(argv)
    for flag, allowed, integer in RANGES:
        value = getattr(args, flag[2:].replace("-", "_"))
        if value is not None:
            check_number(flag, value, Range.parse(allowed), integer)
    boxes = parse_exclude_boxes(args.exclude_boxes)
    if args.threads:
        torch.set_num_threads(args.threads)
    scene = load_scene(args.scene)
    if args.out:
        out = Path(args.out)
    elif args.scene is None:
        out = DEFAULT_OUT
    else:
        out = Path(scene.path).with_name(f"{scene.name}_map.pt")
    config = BuildConfig(
        minutes=args.minutes,
        train_threads=args.train_threads,
        margin_delta=args.margin_delta,
        margin_confidence=args.margin_confidence,
        calibration_views=args.calibration_views,
        coverage_views=args.coverage_views,
        memory_gib=args.memory_gib,
        storage=args.map_storage,
    )
    config.scan.scan_radius = args.scan_radius
    config.scan.max_frames = args.max_frames
    config.scan.exclude_boxes = boxes
    if args.calibrate_only:
        if boxes:
            raise UserError(
                "--exclude-box applies to a build, not to --calibrate-only (the "
                "map keeps the boxes it was built with)"
            )
        return _calibrate_only(
            scene,
            Path(args.map) if args.map else DEFAULT_OUT,
            Path(args.out) if args.out else None,
            config,
        )
    check_out_file(out)  # Before a build of minutes.
    if args.voxel is not None:
        config.field.voxel_size = args.voxel
    if args.beta is not None:
        config.field.beta = args.beta
    if args.truncation is not None:
        config.field.truncation = args.truncation
    try:
        config.field.validate()
    except ValueError as e:
        raise UserError(f"--voxel / --beta / --truncation: {e}") from None
    nerf_map = build_map(scene, config, seed=args.seed)
    save_or_fail(nerf_map, out)
    summary = {k: v for k, v in nerf_map.metadata.items() if k != "heldout_history"}
    print(json.dumps(summary, indent=1))
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)")


def check_out_file(out):
    """`--out` names a checkpoint file in a writable directory, not a directory."""
    if out.is_dir():
        raise UserError(f"--out {out} is a directory; name the checkpoint file (e.g. {out}/map.pt)")
    check_writable(out.parent, "output directory of --out")


def save_or_fail(nerf_map, out):
    """Saves the map at `out`; where that fails (a full disk), keeps it in the temporary
    directory if it can and raises an `OutputError` naming both (exit status 1)."""
    saved, error = save_built_map(nerf_map, out)
    if saved == out:
        return
    reason = one_line(error) if error is not None else "unknown error"
    kept = f"kept the map at {saved}" if saved is not None else "the map was not kept"
    raise OutputError(f"could not write {out} ({reason}); {kept}")


def parse_exclude_boxes(values):
    """`--exclude-box` value lists -> ExcludeBox list; UserError naming a bad one."""
    boxes = []
    for k, v in enumerate(values):
        if len(v) not in (6, 7):
            raise UserError(
                f"--exclude-box #{k + 1} needs 6 or 7 numbers (CX CY CZ SX SY SZ "
                f"[YAW]), got {len(v)}: {' '.join(f'{x:g}' for x in v)}"
            )
        box = ExcludeBox(
            center=list(v[:3]), size=list(v[3:6]), yaw=float(v[6]) if len(v) == 7 else 0.0
        )
        try:
            box.check()
        except ValueError as e:
            raise UserError(f"--exclude-box #{k + 1}: {e}") from None
        boxes.append(box)
    return boxes


def carve_from_own_scan(nerf_map, scene, config):
    """Gives a map without an observed grid the one its build would have carved: its scan
    re-rendered (same scan config, seed and robot height as `build_map`)."""
    seed = int(nerf_map.metadata.get("seed", 0))
    poses = plan_scan_poses(scene, config.scan, seed=seed, extra_heights=robot_heights(scene))
    expected = nerf_map.metadata.get("scan_frames")
    if expected is not None and int(expected) != len(poses):
        raise UserError(
            f"the map's scan had {expected} frames, the planned one {len(poses)}: "
            "cannot re-create its observed grid; rebuild the map"
        )
    scan_cam = scan_camera_config(config.scan)
    renderer = SceneRenderer(scene, scan_cam)
    # The regions its build left out stay left out.
    boxes = [ExcludeBox(**b) for b in nerf_map.metadata.get("exclude_boxes", [])]
    for start in range(0, len(poses), 64):  # In chunks: 3504 frames do not fit at once.
        X = poses[start : start + 64]
        depths = renderer.render_depth(X)
        depths[exclude_pixels(depths, X, scan_cam, boxes)] = 0.0
        nerf_map.observe(depths, X, scan_cam)
    if boxes:
        unobserve_boxes(nerf_map, boxes)
    nerf_map.metadata["observed_fraction"] = float(nerf_map.observed.float().mean())


def _calibrate_only(scene, path, out, config):
    nerf_map = load_map(path, scene=scene)
    out = out or path
    check_out_file(out)
    if not nerf_map.has_observed:  # A map on blocks keeps its observed bits in them.
        print(f"{path}: no observed grid yet; carving one from the map's own scan")
        carve_from_own_scan(nerf_map, scene, config)
    nerf_map.commit()
    calibration = calibrate_map(nerf_map, scene, config)
    save_or_fail(nerf_map, out)
    print(json.dumps(calibration, indent=1))
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
