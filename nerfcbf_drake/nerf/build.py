"""Building a map for a scene: scan it with Drake, fuse, refine, validate, save.

`build_map` is the pretraining of paper §III ("partly pre-trained to enable fast adaptation"):
the same procedure maps any scene, so `ensure_map` can build and cache a map the first time a
scene without one is used.
"""

import dataclasses
import logging
import tempfile
import time
from dataclasses import dataclass
from dataclasses import field as dc_field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Optional, Sequence, Union, cast

import numpy as np
import numpy.typing as npt
import torch
from tqdm import tqdm

from nerfcbf_drake.cache import CACHE_ENV, cache_root, check_writable
from nerfcbf_drake.errors import UserError
from nerfcbf_drake.nerf.accuracy import color_metrics, depth_metrics, heldout_poses
from nerfcbf_drake.nerf.block_field import BlockSdfField
from nerfcbf_drake.nerf.block_fusion import fuse_blocks
from nerfcbf_drake.nerf.blocks import BlockGrid
from nerfcbf_drake.nerf.calibration import (
    COVERAGE_VIEWS_PER_BIN,
    DEFAULT_CONFIDENCE,
    DEFAULT_DELTA,
    DEFAULT_VIEWS,
    TABLE_RIGS,
    calibrate_margin,
    calibrate_margin_table,
    coverage,
)
from nerfcbf_drake.nerf.checkpoint import MapCheckpointError, load_map, save_map
from nerfcbf_drake.nerf.field import BUILT_MAP_BETA, FieldConfig, grid_layout
from nerfcbf_drake.nerf.map import NerfMap, file_sha256, scene_info
from nerfcbf_drake.nerf.scan import (
    ExcludeBox,
    ScanConfig,
    exclude_pixels,
    in_excluded_boxes,
    plan_scan_poses,
    render_frames,
    scan_camera_config,
)
from nerfcbf_drake.nerf.train import DenseGrid, FrameSet, MapTrainer, TrainConfig, fuse_frames
from nerfcbf_drake.sensing.camera import PinholeCameraConfig, cbf_camera_config
from nerfcbf_drake.sensing.drake_render import SceneRenderer
from nerfcbf_drake.sensing.rig import make_rig

if TYPE_CHECKING:  # Annotations only.
    from nerfcbf_drake.scenes.scene import Scene

_log = logging.getLogger(__name__)


def build_field_config() -> FieldConfig:
    """The field of a built map: FieldConfig's grid with a sharp beta = 3 mm.

    With beta = 1 cm, a pixel ray passing within ~1-2 cm of a silhouette collects a partial
    opacity, and its expected depth blends foreground and background (most of the held-out
    error of the old map); at 3 mm that zone is a third as wide.
    """
    return FieldConfig(beta=BUILT_MAP_BETA)


def build_train_config() -> TrainConfig:
    """Refinement of a built map: TrainConfig plus the opacity loss and map-guided samples.

    The opacity loss makes every ray opaque at its observed depth, which thin parts and
    silhouettes otherwise never become (the training render only sees the surface band, so
    a half-transparent leg costs no depth loss). The map-guided samples go where the map's
    own first surface lies in front of the observed one, which keeps the opacity loss from
    fattening silhouettes.
    """
    return TrainConfig(w_opacity=1.0, n_guided=8, guide_stop=0.9)


@dataclass
class BuildConfig:
    """Everything `build_map` needs besides the scene."""

    field: FieldConfig = dc_field(default_factory=build_field_config)
    scan: ScanConfig = dc_field(default_factory=ScanConfig)
    train: TrainConfig = dc_field(default_factory=build_train_config)
    minutes: float = 6.0  # wall-clock budget for the whole build (scan + fit + checks).
    max_iterations: int = 4000  # refinement steps at most (the time budget usually binds).
    eval_every: int = 500  # refinement steps between held-out checks.
    n_heldout: int = 24  # held-out views for the periodic check.
    device: str = "cpu"
    train_threads: int = 0  # torch threads for refinement (0: leave torch's setting).
    # Calibrated min-depth margin (nerf.calibration): risk level, views to calibrate on, fresh
    # views to report its coverage on (0: skip the report).
    margin_delta: float = DEFAULT_DELTA
    # Probability over calibration sets that the map's violation risk is <= margin_delta
    # (calibration-conditional conformal); 0: the marginal split-conformal rank.
    margin_confidence: float = DEFAULT_CONFIDENCE
    calibration_views: int = DEFAULT_VIEWS
    coverage_views: int = DEFAULT_VIEWS
    # What the build may hold (GiB): it sizes the grid (coarser voxels over a region that
    # would not fit, `explored_field_config`) and the scan's frame budget (when
    # `scan.max_frames` is 0) to fit. Room-sized scenes stay far below it.
    memory_gib: float = 3.5
    # A scan pixel with no return (+inf: nothing within the sensor's range) is free space up
    # to depth_max (True) or no evidence (False). None: True where the grid is cut out of a
    # larger scene (outdoors the sky would otherwise stay unknown, i.e. solid, around every
    # view), False for a scene within the scan's reach, whose build stays as it was.
    free_no_return: Optional[bool] = None
    # What the map's SDF is stored in: "dense", one grid over the explored box (coarser voxels
    # where it would not fit); "blocks", sparse 8^3 voxel blocks near what the scan observed
    # (`nerf.block_fusion`, `nerf.block_field`, colour in the blocks too) at the configured
    # voxel whatever the box's size. BUILD_STORAGES.
    storage: str = "dense"
    # Blocks only: build at the voxel a dense grid of the explored box would get within the
    # memory budget (the configured one where that fits, else coarser, with truncation,
    # colour spacing and padding scaled alike: `explored_field_config`), not the configured
    # one whatever the box. A map built on first use (`ensure_map` from the diagram) takes
    # this: nothing there picks a voxel for the scene.
    fit_voxel: bool = False


# Bytes a block build holds per allocated 8^3 block while it trains: the pool's SDF and
# observed bits (the fusion weights are dropped after fusion), Adam's two moments, the sparse
# gradient's accumulator, mark and vertex list, and the renderer's 9^3 slot and skip block
# (x2 during a commit); its colour pool (8 channels on 4^3 vertices at the default spacing)
# with its moments, accumulator, mark and list; and per block of the box (the tables of the
# grid and the renderer).
BYTES_PER_BLOCK = (
    512 * (4 + 1 + 8 + 4 + 1 + 4) + 2 * (729 * 4 + 512) + 64 * (8 * (4 + 8 + 4) + 1 + 4)
)
BYTES_PER_BOX_BLOCK = 8 + 1 + 4 + 2 * (4 + 4) + 1
# Share of a block build's memory budget kept for the blocks (the frames get the rest):
# the allocated blocks are known only once the frames are fused.
BLOCK_SHARE = 0.35
# Peak bytes the build holds per SDF vertex: the grid, its gradient and LazyAdam's two
# moments, the fusion weights and observed bits, the renderer's snapshot, its solid copy and
# skip grid (twice during a commit), the trainer's guide renderer and the colour grid (8
# channels at twice the spacing) with its gradient and moments. The sparse gradients'
# accumulators (`nerf.sparse_grad`) stand in for the dense gradients and add a mark byte and
# a 4-byte list entry per vertex of each grid (~6 bytes per SDF vertex).
BYTES_PER_VERTEX = 70
# Bytes the build holds besides the grid and frames: torch, Drake's renderer, the mesh.
BASE_BYTES = 600 * 2**20
# The widest vertical half-angle of the robot's cameras (ring4-tall: atan(50 / 60) = 39.8
# deg): a level camera at the robot's height sees nothing within depth_max above
# height + depth_max * tan of it, so the grid stops there.
VIEW_HALF_ANGLE = np.radians(40.0)
CAMERA_HEADROOM = 0.5  # m of map kept above the robot's cameras, whatever the scene's top.
MIN_FRAMES = 100  # A frame budget below this would not observe a region.


def robot_heights(scene: "Scene") -> list[float]:
    """The robot camera's height in this scene (from its start pose), as a list."""
    try:
        from nerfcbf_drake.scenes.scene import default_start_pose

        return [float(default_start_pose(scene)[2])]
    except (ImportError, ValueError, RuntimeError, AttributeError):
        return []


def explored_bounds(
    scene: "Scene", poses: npt.ArrayLike, sensor_range: float, heights: Sequence[float] = ()
) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) the map of an exploration scan covers: the scan's viewpoints plus the sensor
    range around them (in the plane), from the floor up to what a level robot camera at
    `heights` can see within that range (`VIEW_HALF_ANGLE`), cut to the scene's bounds.

    A scene that lies within that reach (a room) gets exactly its own bounds, as before. Over
    a flat or low scene (a ground plane) the box reaches at least `CAMERA_HEADROOM` above the
    robot's cameras, so the free space they move in is in the map (not outside its grid)."""
    lo, hi = (np.asarray(b, np.float64) for b in scene.bounds)
    positions = np.asarray(poses)[:, :3, 3]
    # The robot's own height where known (the scan's higher views add nothing the robot's
    # cameras need), else the scan's highest viewpoint.
    camera = max(list(heights) or [positions[:, 2].max()])
    top = camera + sensor_range * np.tan(VIEW_HALF_ANGLE)
    want_lo = np.r_[positions[:, :2].min(0) - sensor_range, -np.inf]
    want_hi = np.r_[positions[:, :2].max(0) + sensor_range, top]
    box_lo, box_hi = np.maximum(lo, want_lo), np.minimum(hi, want_hi)
    box_hi[2] = max(box_hi[2], camera + CAMERA_HEADROOM)
    return box_lo, box_hi


def grid_vertices(lo: npt.ArrayLike, hi: npt.ArrayLike, field_config: FieldConfig) -> int:
    """How many SDF vertices an `SdfGridField` over [lo, hi] with this config holds."""
    extent = np.asarray(hi, np.float64) - np.asarray(lo, np.float64) + 2 * field_config.padding
    return int(np.prod(np.ceil(extent / field_config.voxel_size) + 1))


def explored_field_config(
    field_config: FieldConfig, lo: npt.ArrayLike, hi: npt.ArrayLike, max_vertices: int
) -> FieldConfig:
    """`field_config`, or where its grid over [lo, hi] would hold more than `max_vertices`,
    the same field at the smallest whole-centimetre voxel that fits, with the colour spacing,
    truncation and padding scaled alike (so each stays the same number of voxels)."""
    if grid_vertices(lo, hi, field_config) <= max_vertices:
        return field_config
    base = field_config.voxel_size
    voxel = np.ceil(100 * base) / 100
    while True:
        scale = voxel / base
        coarse = dataclasses.replace(
            field_config,
            voxel_size=float(voxel),
            color_voxel_size=float(field_config.color_voxel_size * scale),
            truncation=float(field_config.truncation * scale),
            padding=float(field_config.padding * scale),
        )
        if grid_vertices(lo, hi, coarse) <= max_vertices:
            return coarse.validate()
        voxel = round(voxel + 0.01, 2)


def plan_build(
    scene: "Scene", config: "BuildConfig", seed: int = 0, progress: bool = True
) -> tuple[np.ndarray, FieldConfig, tuple[np.ndarray, np.ndarray]]:
    """The scan poses and field config of a build within `config.memory_gib`.

    The grid covers `explored_bounds`; it may take half the memory budget (coarser voxels
    where the region is too large for the configured ones), and the frames what is left (the
    scan's frame budget, unless `config.scan.max_frames` sets one).

    Returns (poses (N, 4, 4), FieldConfig, (lo, hi) of the grid).
    """
    if not config.memory_gib > 0:
        raise ValueError(f"memory_gib must be > 0, got {config.memory_gib}")
    if config.storage not in BUILD_STORAGES:
        raise ValueError(
            f"BuildConfig.storage must be one of {', '.join(BUILD_STORAGES)}, "
            f"got {config.storage!r}"
        )
    heights = robot_heights(scene)
    scan_cam = scan_camera_config(config.scan)
    budget = config.memory_gib * 2**30
    poses = plan_scan_poses(scene, config.scan, seed=seed, extra_heights=heights, progress=progress)
    lo, hi = explored_bounds(scene, poses, scan_cam.depth_max, heights)
    field_config, grid_bytes = _STORAGES[config.storage].plan(config, lo, hi, budget)
    if not config.scan.max_frames:
        frame_bytes = scan_cam.width * scan_cam.height * (4 + 3)  # z-depth + RGB.
        left = budget - BASE_BYTES - grid_bytes
        max_frames = int(left // frame_bytes)
        if max_frames < MIN_FRAMES:
            raise ValueError(
                f"memory_gib {config.memory_gib} leaves room for {max(max_frames, 0)}"
                f" scan frames of scene '{scene.name}' (at least {MIN_FRAMES}): "
                "raise it or lower the scan radius"
            )
        if len(poses) > max_frames:
            scan = dataclasses.replace(config.scan, max_frames=max_frames)
            poses = plan_scan_poses(
                scene, scan, seed=seed, extra_heights=heights, progress=progress
            )
            lo, hi = explored_bounds(scene, poses, scan_cam.depth_max, heights)
    return poses, field_config, (lo, hi)


def _heldout(
    scene: "Scene", config: BuildConfig, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, PinholeCameraConfig]:
    """The held-out views: poses, Drake's true depth and colour there (one renderer), and
    the camera."""
    cam = cbf_camera_config()
    X = heldout_poses(
        scene, config.n_heldout, seed=seed + 777, config=config.scan, heights=robot_heights(scene)
    )
    renderer = SceneRenderer(scene, cam)
    return X, renderer.render_depth(X), renderer.render_color(X), cam


def build_map(
    scene: "Scene", config: Optional[BuildConfig] = None, seed: int = 0, progress: bool = True
) -> NerfMap:
    """Scans `scene` with Drake and trains a map of it.

    Args:
        scene: nerfcbf_drake.scenes.scene.Scene.
        config: BuildConfig.
        seed: seeds the scan's yaw offsets, ray sampling and held-out views.
        progress: show tqdm progress bars.

    Returns:
        NerfMap with metadata (timings, held-out depth L1 against Drake's true depth).
    """
    config = config or BuildConfig()
    check_exclude_boxes(config.scan.exclude_boxes)
    if config.storage in _STORAGES:  # `plan_build` names the choices otherwise.
        _STORAGES[config.storage].check(config)
    start = time.perf_counter()
    torch.manual_seed(seed)

    poses, field_config, (lo, hi) = plan_build(scene, config, seed, progress)
    if progress and field_config is not config.field:
        print(
            f"map grid: {lo.round(2)} .. {hi.round(2)} m at {100 * field_config.voxel_size:.0f}"
            f" cm voxels (the configured {100 * config.field.voxel_size:.0f} cm would exceed "
            f"half of memory_gib {config.memory_gib})"
        )
    scan_cam = scan_camera_config(config.scan)
    depths, colors, excluded = _scan(scene, config, poses, scan_cam, progress)
    t_scan = time.perf_counter() - start

    nerf_map, free_no_return = _fuse(
        scene, config, field_config, (lo, hi), depths, poses, scan_cam, progress
    )
    # Colour as configured; no map-guided samples where the field refuses them (on blocks).
    train_config = nerf_map.field.train_config(config.train, online=False)
    t_fuse = time.perf_counter() - start - t_scan

    heldout = _heldout(scene, config, seed)
    X_held, true_held, true_held_color, cam = heldout
    nerf_map.commit()
    history = [
        {"iteration": 0, **depth_metrics(nerf_map.render_depth(X_held, cam), true_held, cam)}
    ]
    frames = FrameSet(depths, colors, poses, scan_cam, device=config.device, excluded=excluded)
    trainer = MapTrainer(nerf_map.field, train_config, seed=seed)
    # Leave time for the final check and saving.
    deadline = start + 60.0 * config.minutes - 15.0
    iteration, t_refine, t_checks = _refine(
        nerf_map, trainer, frames, config, deadline, heldout, history, progress
    )
    nerf_map.commit()
    final = depth_metrics(nerf_map.render_depth(X_held, cam), true_held, cam)
    history.append({"iteration": iteration, **final})
    colour = color_metrics(nerf_map.render_color(X_held, cam), true_held_color, true_held)
    t_calibration = time.perf_counter()
    calibrate_map(nerf_map, scene, config, progress)
    t_calibration = time.perf_counter() - t_calibration
    nerf_map.metadata.update(
        {
            "seed": seed,
            "scan_frames": int(len(poses)),
            "grid_bounds": [[float(v) for v in lo], [float(v) for v in hi]],
            "grid_vertices": int(np.prod(nerf_map.field.grid_shape)),
            "storage": config.storage,
            "free_no_return": bool(free_no_return),
            "scan_resolution": [scan_cam.width, scan_cam.height],
            "iterations": iteration,
            "time_scan_s": round(t_scan, 2),
            "time_fuse_s": round(t_fuse, 2),
            "time_refine_s": round(t_refine, 2),
            "time_checks_s": round(t_checks, 2),
            "time_calibration_s": round(t_calibration, 2),
            "observed_fraction": nerf_map.observed_fraction(),
            "time_total_s": round(time.perf_counter() - start, 2),
            **_heldout_metadata(final, colour, history),
            "torch_version": str(torch.__version__),
            "threads": torch.get_num_threads(),
        }
    )
    if excluded is not None:  # Exactly when the scan left boxes out.
        nerf_map.metadata["excluded_pixel_fraction"] = float(excluded.mean())
    return nerf_map


def _scan(
    scene: "Scene",
    config: BuildConfig,
    poses: np.ndarray,
    scan_cam: PinholeCameraConfig,
    progress: bool,
) -> tuple[np.ndarray, np.ndarray, Optional[np.ndarray]]:
    """The scan's frames rendered by Drake: (depths, colours, the excluded pixels or None
    without exclude boxes). Excluded pixels read depth 0 (no data)."""
    with tqdm(total=len(poses), desc="scan (Drake render)", disable=not progress) as bar:
        depths, colors = render_frames(SceneRenderer(scene, scan_cam), poses, progress=bar)
    boxes = config.scan.exclude_boxes
    excluded = None
    if boxes:
        # Regions left out of the map: the rays entering them are no data (never fused,
        # never trained, colour included), as if the robot had never looked there.
        excluded = exclude_pixels(depths, poses, scan_cam, boxes)
        depths[excluded] = 0.0
    return depths, colors, excluded


def _fuse(
    scene: "Scene",
    config: BuildConfig,
    field_config: FieldConfig,
    bounds: tuple[np.ndarray, np.ndarray],
    depths: np.ndarray,
    poses: np.ndarray,
    scan_cam: PinholeCameraConfig,
    progress: bool,
) -> tuple[NerfMap, bool]:
    """The scan's frames fused into a new map of `config.storage` over `bounds`, and whether
    pixels with no return counted as free space up to depth_max (`BuildConfig.free_no_return`;
    by default where the grid is cut out of a larger scene)."""
    lo, hi = bounds
    cropped = not (np.array_equal(lo, scene.bounds[0]) and np.array_equal(hi, scene.bounds[1]))
    free_no_return = cropped if config.free_no_return is None else config.free_no_return
    free_depth = scan_cam.depth_max - field_config.truncation if free_no_return else 0.0
    nerf_map = _STORAGES[config.storage].fuse(
        scene, field_config, bounds, depths, poses, scan_cam, config, free_depth, progress
    )
    return nerf_map, free_no_return


def _refine(
    nerf_map: NerfMap,
    trainer: MapTrainer,
    frames: FrameSet,
    config: BuildConfig,
    deadline: float,
    heldout: tuple[np.ndarray, np.ndarray, np.ndarray, PinholeCameraConfig],
    history: list[dict[str, Any]],
    progress: bool,
) -> tuple[int, float, float]:
    """Refines the fused map until `config.max_iterations` or the `deadline`
    (time.perf_counter), checking it on the held-out views every `config.eval_every` steps
    (appended to `history`). Returns (steps, seconds training, seconds checking)."""
    X_held, true_held, _, cam = heldout
    iteration = 0
    # Refinement runs many small ops; on a loaded 2-core machine OpenMP barriers across two
    # threads cost more than they gain, hence the option to train single-threaded.
    saved_threads = torch.get_num_threads()
    if config.train_threads:
        torch.set_num_threads(config.train_threads)
    t_refine0, t_checks = time.perf_counter(), 0.0
    with tqdm(total=config.max_iterations, desc="refine", disable=not progress) as bar:
        while iteration < config.max_iterations and time.perf_counter() < deadline:
            losses = trainer.step(frames)
            iteration += 1
            bar.update(1)
            if iteration % config.eval_every == 0:
                t_check = time.perf_counter()
                nerf_map.commit()
                m = depth_metrics(nerf_map.render_depth(X_held, cam), true_held, cam)
                history.append({"iteration": iteration, **m})
                bar.set_postfix(
                    loss=f"{losses['loss']:.4f}", heldout_l1_cm=f"{100 * m['depth_l1']:.2f}"
                )
                t_checks += time.perf_counter() - t_check
    t_refine = time.perf_counter() - t_refine0 - t_checks
    torch.set_num_threads(saved_threads)
    return iteration, t_refine, t_checks


def _heldout_metadata(
    final: dict[str, Any], colour: dict[str, Any], history: list[dict[str, Any]]
) -> dict[str, Any]:
    """The metadata entries of the final held-out check (depth and colour) and its history."""
    return {
        "heldout_depth_l1_m": final["depth_l1"],
        "heldout_min_depth_err_p95_m": final["min_depth_err_p95"],
        "heldout_color_l1": colour["color_l1"],
        "heldout_color_psnr_db": colour["color_psnr_db"],
        "heldout_color_l1_grey": colour["color_l1_grey"],
        "heldout_history": history,
    }


def _fuse_dense_map(
    scene: "Scene",
    field_config: FieldConfig,
    bounds: tuple[np.ndarray, np.ndarray],
    depths: np.ndarray,
    poses: np.ndarray,
    scan_cam: PinholeCameraConfig,
    config: BuildConfig,
    free_depth: float,
    progress: bool,
) -> NerfMap:
    """A dense map (`BuildConfig.storage = "dense"`): the scan's frames fused into one grid
    over the explored box; the vertices fusion updated are the ones the scan observed."""
    nerf_map = NerfMap.for_scene(scene, field_config, device=config.device, bounds=bounds)
    if config.scan.exclude_boxes:
        # Recorded first: a map with regions left out reads views from inside unobserved
        # space as blocked (`NerfMap.blocks_inside_unobserved`), in its checks too.
        nerf_map.metadata["exclude_boxes"] = [
            dataclasses.asdict(b) for b in config.scan.exclude_boxes
        ]
    with tqdm(total=len(poses), desc="fuse", disable=not progress) as bar:
        weights = fuse_frames(
            cast(DenseGrid, nerf_map.field),  # `for_scene` makes a dense `SdfGridField`.
            depths,
            poses,
            scan_cam,
            max_weight=config.train.max_fusion_weight,
            progress=bar,
            free_depth=free_depth,
        )
    # The rest renders as occupied from the first commit on (`nerf.observed`).
    nerf_map.observed = weights > 0
    if config.scan.exclude_boxes:
        # Fusion also updates vertices up to a truncation behind a surface and within a
        # pixel's footprint of a ray: inside an excluded box none may count as observed.
        unobserve_boxes(nerf_map, config.scan.exclude_boxes)
    return nerf_map


def _plan_dense(
    config: BuildConfig, lo: np.ndarray, hi: np.ndarray, budget: float
) -> tuple[FieldConfig, float]:
    """(FieldConfig, grid bytes) of a dense build: the configured voxel, or the coarsest
    whole centimetre that fits half the budget."""
    field_config = explored_field_config(config.field, lo, hi, int(0.5 * budget / BYTES_PER_VERTEX))
    return field_config, BYTES_PER_VERTEX * grid_vertices(lo, hi, field_config)


def _plan_blocks(
    config: BuildConfig, lo: np.ndarray, hi: np.ndarray, budget: float
) -> tuple[FieldConfig, float]:
    """(FieldConfig, grid bytes) of a block build: the configured voxel (memory follows the
    surface), or with `fit_voxel` the dense grid's; the blocks' share of the budget."""
    field_config = (
        explored_field_config(config.field, lo, hi, int(0.5 * budget / BYTES_PER_VERTEX))
        if config.fit_voxel
        else config.field
    )
    return field_config, BLOCK_SHARE * budget


def _fuse_block_map(
    scene: "Scene",
    field_config: FieldConfig,
    bounds: tuple[np.ndarray, np.ndarray],
    depths: np.ndarray,
    poses: np.ndarray,
    scan_cam: PinholeCameraConfig,
    config: BuildConfig,
    free_depth: float,
    progress: bool,
) -> NerfMap:
    """A map on sparse blocks (`BuildConfig.storage = "blocks"`): the scan's frames fused
    into a `BlockGrid` over the explored box at the configured voxel, its pool the trainable
    SDF of a `BlockSdfField`."""
    # The grid an SdfGridField over the box would have: the same vertices, in blocks.
    origin, shape = grid_layout(bounds[0], bounds[1], field_config)
    grid = BlockGrid(
        torch.tensor(origin, dtype=torch.float32),
        field_config.voxel_size,
        shape,
        field_config.truncation,
    )
    fuse_blocks(
        grid,
        depths,
        poses,
        scan_cam,
        max_weight=config.train.max_fusion_weight,
        free_depth=free_depth,
        progress=progress,
    )
    grid.drop_weights()  # Training, checks and the checkpoint do not read them.
    if grid.allocated == 0:
        raise UserError(
            f"the scan of scene '{scene.name}' observed no surface to map (no "
            "block allocated): check the start pose and the scan radius"
        )
    # What training will hold, now that the blocks are known: over their share of the
    # budget, the build goes on (the frames are already in memory) but says so.
    need = BYTES_PER_BLOCK * grid.allocated + BYTES_PER_BOX_BLOCK * grid.state.numel()
    share = BLOCK_SHARE * config.memory_gib * 2**30
    if need > share:
        _log.warning(
            "the map's %d blocks need about %.2f GiB to train, over the %.2f GiB "
            "the build kept for them (%.0f %% of memory_gib %.1f): expect a peak "
            "above memory_gib; a coarser --voxel or a narrower --truncation "
            "allocates fewer",
            grid.allocated,
            need / 2**30,
            share / 2**30,
            100 * BLOCK_SHARE,
            config.memory_gib,
        )
    # Colour on the blocks where the build trains it (`w_color = 0`: geometry only, no pool).
    field = BlockSdfField(grid, field_config, color=config.train.w_color > 0)
    field.construct_bounds = ([float(v) for v in bounds[0]], [float(v) for v in bounds[1]])
    nerf_map = NerfMap(field, scene=scene_info(scene))
    nerf_map.metadata.update(
        {
            "blocks_allocated": int(grid.allocated),
            "blocks_total": int(grid.state.numel()),
            "block_training_bytes_estimate": int(need),
        }
    )
    return nerf_map


def _check_dense_build(config: BuildConfig) -> None:
    """A dense build does whatever BuildConfig asks."""


def _check_block_build(config: BuildConfig) -> None:
    """What a block build cannot do yet, refused before the scan starts."""
    if config.scan.exclude_boxes:
        raise UserError(
            "a map on sparse blocks cannot leave regions out yet (exclude_boxes): "
            "build it with storage 'dense'"
        )
    if torch.device(config.device).type != "cpu":
        raise UserError(
            f"a map on sparse blocks is fused and rendered on the CPU; got device {config.device!r}"
        )


@dataclass(frozen=True)
class _Storage:
    """What a build does for one `BuildConfig.storage`."""

    check: Callable  # (BuildConfig) -> None: refuses what this storage cannot build.
    plan: Callable  # (BuildConfig, lo, hi, budget) -> (FieldConfig, grid bytes).
    fuse: Callable  # (scene, FieldConfig, bounds, depths, poses, ...) -> the fused NerfMap.
    cache_suffix: str  # of `cached_map_path`'s file name.


_STORAGES = {
    "dense": _Storage(_check_dense_build, _plan_dense, _fuse_dense_map, ""),
    "blocks": _Storage(_check_block_build, _plan_blocks, _fuse_block_map, "_blocks"),
}
BUILD_STORAGES = tuple(_STORAGES)  # BuildConfig.storage


def unobserve_boxes(nerf_map: NerfMap, boxes: Sequence[ExcludeBox]) -> None:
    """Marks every vertex of the map's grid inside one of `boxes` unobserved (renders see it
    after the next `commit`)."""
    # Only a dense map keeps an observed grid (block builds refuse exclude boxes).
    observed = nerf_map.observed
    assert observed is not None, "unobserve_boxes: the map has no observed grid"
    points = cast(DenseGrid, nerf_map.field).vertex_points().detach().cpu().numpy()
    inside = torch.from_numpy(in_excluded_boxes(points, boxes))
    nerf_map.observed = observed & ~inside.to(observed.device)


def check_exclude_boxes(boxes: Sequence[ExcludeBox]) -> None:
    """Validates a scan's exclude boxes; raises UserError naming the bad one."""
    for k, box in enumerate(boxes):
        try:
            box.check()
        except (ValueError, TypeError) as e:
            raise UserError(f"scan.exclude_boxes[{k}]: {e}") from None


def calibrate_map(
    nerf_map: NerfMap,
    scene: "Scene",
    config: Optional[BuildConfig] = None,
    progress: bool = False,
) -> Optional[dict[str, Any]]:
    """Calibrates the map's min-depth margin at the robot's height (`nerf.calibration`) and,
    with `config.coverage_views`, measures its coverage on fresh views; both go into the
    metadata (`progress`: tqdm bars). Returns the calibration dict."""
    config = config or BuildConfig()
    heights = robot_heights(scene)
    if not heights:
        _log.warning(
            "scene '%s' has no robot start pose: map left uncalibrated (margin 0)", scene.name
        )
        return None
    calibration = calibrate_margin(
        nerf_map,
        scene,
        heights[0],
        delta=config.margin_delta,
        n_views=config.calibration_views,
        confidence=config.margin_confidence or None,
        progress=progress,
        scan=config.scan,
    )
    if config.coverage_views:
        calibration["coverage"] = coverage(
            nerf_map,
            scene,
            heights[0],
            n_views=config.coverage_views,
            progress=progress,
            scan=config.scan,
        )
    for rig, draws in TABLE_RIGS.items():  # Margins per range, in each rig's own metric.
        calibrate_margin_table(
            nerf_map,
            scene,
            heights[0],
            make_rig(rig),
            delta=config.margin_delta,
            views_per_bin=config.calibration_views,
            confidence=config.margin_confidence or None,
            scan=config.scan,
            coverage_views=min(config.coverage_views, COVERAGE_VIEWS_PER_BIN),
            draws_per_view=draws,
        )
    return calibration


def default_cache_dir() -> Path:
    """The maps folder of the cache (`nerfcbf_drake.cache`: $NERFCBF_CACHE_DIR/maps)."""
    return cache_root() / "maps"


def cached_map_path(
    scene: "Scene", cache_dir: Optional[Union[str, Path]] = None, storage: str = "dense"
) -> Path:
    """Where `ensure_map` keeps the map of a scene: named by its content hash (and, for a
    map on blocks, `BuildConfig.storage`, so the two builds of a scene are kept apart)."""
    digest = file_sha256(scene.path)[:16]
    suffix = _STORAGES[storage].cache_suffix
    return Path(cache_dir or default_cache_dir()) / f"{scene.name}_{digest}{suffix}.pt"


def ensure_map(
    scene: "Scene",
    cache_dir: Optional[Union[str, Path]] = None,
    config: Optional[BuildConfig] = None,
    seed: int = 0,
    progress: bool = True,
    device: str = "cpu",
) -> NerfMap:
    """Returns a map of `scene`, building and caching it first if none exists yet.

    A cached map that fails validation (corrupt, old version) is rebuilt. The cache folder
    must be writable before a build starts (else `UserError`); if saving still fails after the
    build, the map is kept: saved to the temporary directory (with a warning naming the file),
    or returned from memory.
    """
    path = cached_map_path(scene, cache_dir, (config or BuildConfig()).storage)
    if path.is_file():
        try:
            return load_map(path, scene=scene, device=device)
        except MapCheckpointError as e:
            if progress:
                print(f"rebuilding map: {e}")
    try:
        check_writable(path.parent, "map cache directory")
    except UserError as e:
        raise UserError(
            f"{e}; set {CACHE_ENV} to a writable directory, or pass a map file (config key 'map')"
        ) from None
    if progress:
        print(f"no map for scene '{scene.name}' yet: building one into {path}")
    nerf_map = build_map(scene, config, seed=seed, progress=progress)
    saved, _ = save_built_map(nerf_map, path)
    if saved is not None:
        return load_map(saved, scene=scene, device=device)
    _log.warning("the built map of scene '%s' lives only in memory for this run", scene.name)
    field = nerf_map.field
    assert isinstance(field, torch.nn.Module)  # Every storage is a torch module.
    field.to(device)
    return nerf_map


def save_built_map(
    nerf_map: NerfMap, path: Union[str, Path]
) -> tuple[Optional[Path], Optional[Exception]]:
    """Saves a map that took minutes to build at `path`, or where that fails (a full disk)
    in the temporary directory, with a warning naming the file. Returns (where it was saved,
    None if nowhere; the error that stopped the save at `path`, or None)."""
    path = Path(path)
    first_error = None
    for target in (path, Path(tempfile.gettempdir()) / path.name):
        try:
            save_map(nerf_map, target)
        except (OSError, RuntimeError) as e:  # torch.save raises RuntimeError for I/O too.
            _log.warning("could not save the built map to %s (%s)", target, e)
            first_error = first_error or e
            continue
        if target != path:
            _log.warning("saved the built map to %s instead; pass it as the map file", target)
        return target, first_error
    return None, first_error
