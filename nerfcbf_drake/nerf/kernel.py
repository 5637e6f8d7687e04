"""The compiled CPU render kernel: typed calls, CPU dispatch and the thread split.

Pure PyTorch pays a full pass over memory for every elementwise operation, so a ray marcher
that needs ~20 steps per ray over 800k rays (100 candidates at 120x68) cannot fit in a 100 ms
control period on two cores (measured: a trilinear `grid_sample` alone costs ~80 ms per 800k
points). The same algorithm as `FastDepthRenderer._render_torch`, written per ray in C
(`nerf/_kernel/`), touches each ray's data once.

The C source is built into the extension `nerfcbf_drake.nerf._nskernel` when the package is
installed (`setup.py`; in a checkout, `python setup.py build_ext --inplace`); nothing is
compiled at import or at run time. The extension holds the kernel twice, for the baseline
ISA and for AVX2 + FMA, and runs the AVX2 build where the CPU has both
(`kernel_info()`); `NERFCBF_SCALAR_KERNEL=1` or `isa="scalar"` forces the baseline one.
Each call releases the GIL: a render is split over a small pool of Python threads, and a
mapping thread keeps running while the filter renders.

Without the extension (or with `NERFCBF_DISABLE_C_KERNEL=1`), `available()` is False, one
WARNING says what that costs, and the callers run the PyTorch implementation, which gives
the same depths.
"""

import logging
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Optional, Sequence

import numpy as np
import numpy.typing as npt

try:
    import nerfcbf_drake.nerf._nskernel as _nskernel

    _UNAVAILABLE = None
except ImportError as e:  # Not built: an install from source always builds it.
    _nskernel = None
    _UNAVAILABLE = f"the extension nerfcbf_drake.nerf._nskernel is not built ({e})"

_log = logging.getLogger(__name__)
_lock = threading.Lock()
_warned = False
_warned_groups = False
_pools: dict[int, ThreadPoolExecutor] = {}
_bundle_cache: dict[tuple, np.ndarray] = {}


@dataclass(frozen=True)
class MarchSettings:
    """The ray marcher's settings, shared by the C kernel and the PyTorch renderer (the C
    side reads each field by name; see `FastDepthRenderer.march_settings` for their values).
    Lengths in meters; rays are parametrised by z-depth."""

    origin: tuple  # (x, y, z) world position of grid vertex (0, 0, 0).
    voxel_size: float
    beta: float  # logistic scale of the NeuS opacity.
    truncation: float  # the SDF read outside the grid.
    t_near: float  # every ray's depth range.
    t_far: float
    band_step: float  # fixed step near the surface.
    gain: float  # sphere-tracing step = gain * (sdf - margin).
    min_transmittance: float  # a ray stops below this transmittance.
    margin: float  # sphere tracing aims this far short of the surface.
    max_step: float  # longest step inside active cells.
    band: float  # SDF below which a cell is active.


def available() -> bool:
    """Whether the compiled kernel can be used; the first time it cannot, one WARNING says
    why and what that costs."""
    global _warned
    reason = unavailable_reason()
    if reason is not None and not _warned:
        with _lock:
            if not _warned:
                _warned = True
                _log.warning(
                    "render kernel unavailable: %s. The NeRF renderer, TSDF fusion and the "
                    "skip grid fall back to PyTorch, ~18x slower on CPU: the 10 Hz filter "
                    "loop may not keep up. Build it by installing the package "
                    "(pip install -e .) or with `python setup.py build_ext --inplace`.",
                    reason,
                )
    return reason is None


def unavailable_reason() -> Optional[str]:
    """Why the kernel cannot be used, or None when it can."""
    if os.environ.get("NERFCBF_DISABLE_C_KERNEL"):
        return "disabled by NERFCBF_DISABLE_C_KERNEL"
    return _UNAVAILABLE


def _require():
    if not available():
        raise RuntimeError(f"C render kernel unavailable: {unavailable_reason()}")
    return _nskernel


def _isa(isa):
    """The ISA a call asks for: explicit, else 'scalar' under NERFCBF_SCALAR_KERNEL, else
    'auto' (AVX2 where the CPU has it)."""
    if isa is not None:
        return isa
    return "scalar" if os.environ.get("NERFCBF_SCALAR_KERNEL") else "auto"


def kernel_info() -> dict:
    """What runs: {'available', 'reason', 'compiled' (builds in the extension),
    'cpu_avx2_fma', 'isa' (what a call without `isa` uses now)}."""
    if not available():
        return {
            "available": False,
            "reason": unavailable_reason(),
            "compiled": (),
            "cpu_avx2_fma": False,
            "isa": None,
        }
    info = _nskernel.kernel_info()
    return {
        "available": True,
        "reason": None,
        "compiled": info["compiled"],
        "cpu_avx2_fma": info["cpu_avx2_fma"],
        "isa": "scalar" if _isa(None) == "scalar" else info["default_isa"],
    }


def simd_available() -> bool:
    """Whether the 8-lane AVX2 marcher can run here (built, and the CPU has AVX2 and FMA)."""
    return available() and bool(_nskernel.kernel_info()["cpu_avx2_fma"])


def _pool(threads):
    """A persistent thread pool per size (threads block on futures, they do not spin)."""
    with _lock:
        if threads not in _pools:
            _pools[threads] = ThreadPoolExecutor(threads, thread_name_prefix="nerf_render")
        return _pools[threads]


def tile_bundles(rays: npt.ArrayLike, image_shape: Sequence[int], tile: int) -> np.ndarray:
    """Per pixel tile, the ray bundle the C kernel cone-marches: (n_tiles, 3) float32 rows
    (x, y of the tiles's mean camera ray (z = 1), the largest distance of one of its pixel
    rays from that mean), tiles in row-major order.

    Args:
        rays: (h * w, 3) camera-frame ray directions with z = 1, row-major pixels.
        image_shape: (h, w).
        tile: tile side in pixels (edge tiles may be smaller).
    """
    h, w = image_shape
    rc = np.asarray(rays, np.float64).reshape(h, w, 3)
    # Cached per camera: renderers are rebuilt at every map commit, and the loop below takes
    # ~15 ms, which the first prediction after a commit would otherwise pay.
    key = (h, w, int(tile), rc.tobytes())
    with _lock:
        if key in _bundle_cache:
            return _bundle_cache[key]
    rows = []
    for v0 in range(0, h, tile):
        for u0 in range(0, w, tile):
            block = rc[v0 : v0 + tile, u0 : u0 + tile].reshape(-1, 3)
            mean = block.mean(axis=0)
            mean[2] = 1.0
            rho = np.sqrt(((block - mean) ** 2).sum(axis=1)).max()
            # Rounded up: the bundle radius must not be underestimated.
            rows.append((mean[0], mean[1], rho * 1.0001 + 1e-6))
    out = np.asarray(rows, np.float32)
    out.flags.writeable = False
    with _lock:
        if len(_bundle_cache) >= 8:
            _bundle_cache.clear()
        _bundle_cache[key] = out
    return out


def _render_inputs(
    sdf: Any,
    skip: Optional[npt.ArrayLike],
    poses: npt.ArrayLike,
    rays: npt.ArrayLike,
    image_shape: Optional[Sequence[int]],
    tile: int,
    bundles: Optional[npt.ArrayLike],
) -> tuple[Any, Any, Any, np.ndarray, np.ndarray, int, int, int, Optional[np.ndarray]]:
    """The inputs as contiguous arrays of the kernel's types (the kernel checks shapes)."""
    p = np.shape(rays)[0]
    h, w = image_shape if image_shape is not None else (1, p)
    tile = int(tile)
    if tile < 1:
        raise ValueError(f"tile must be >= 1, got {tile}")
    if tile > 1 and bundles is None:
        bundles = tile_bundles(rays, (h, w), tile)
    if tile == 1:
        bundles = None
    poses = np.ascontiguousarray(poses, np.float64)
    if poses.ndim == 2:
        poses = poses[None]
    blocks = getattr(sdf, "kernel_blocks", None)  # nerf.blocks.RenderBlocks
    if blocks is not None:
        sdf = skip = None
    else:
        sdf, skip = np.ascontiguousarray(sdf, np.float32), np.ascontiguousarray(skip, np.uint8)
    return (
        sdf,
        skip,
        blocks,
        poses,
        np.ascontiguousarray(rays, np.float32),
        int(h),
        int(w),
        tile,
        None if bundles is None else np.ascontiguousarray(bundles, np.float32),
    )


def render_depth(
    sdf: Any,
    skip: Optional[np.ndarray],
    settings: MarchSettings,
    poses: npt.ArrayLike,
    rays: npt.ArrayLike,
    num_threads: int = 1,
    steps: Optional[np.ndarray] = None,
    image_shape: Optional[Sequence[int]] = None,
    tile: int = 1,
    bundles: Optional[np.ndarray] = None,
    isa: Optional[str] = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Renders expected z-depth images with the C kernel.

    Args:
        sdf: (nz, ny, nx) float32 vertex SDF, or a `nerf.blocks.RenderBlocks` holding the
            SDF and the skip grid as 8^3 blocks (`skip` is then not read).
        skip: (nz-1, ny-1, nx-1) uint8 empty-space distance in cells.
        settings: the marcher's settings.
        poses: (N, 4, 4) camera poses X_WC.
        rays: (P, 3) camera-frame ray directions with z = 1, row-major pixels.
        num_threads: Python threads to split the work over (1: the calling thread only).
        steps: optional (N, P) int32 array that receives each ray's step count (profiling).
        image_shape: (h, w) with h * w = P; needed for tile > 1 (default: one row).
        tile: pixel tile size; each tile's ray bundle is cone-marched through the skip grid
            once and its pixels start from that conservative depth (1: no tiles).
        bundles: tile_bundles(rays, image_shape, tile), if already computed.
        isa: "avx2" (the 8-lane marcher), "scalar", or None: AVX2 where the CPU has it,
            unless NERFCBF_SCALAR_KERNEL is set (same depths to float rounding).

    Returns:
        depth (N, P) float32 (inf where nothing was hit), accumulated opacity (N, P) float32.

    Raises:
        TypeError / ValueError: an array of the wrong dtype or shape, or a bad setting.
        RuntimeError: the kernel is not available.
    """
    ext = _require()
    sdf, skip, blocks, poses, rays, h, w, tile, bundles = _render_inputs(
        sdf, skip, poses, rays, image_shape, tile, bundles
    )
    n, p = poses.shape[0], rays.shape[0]
    depth = np.empty((n, p), np.float32)
    acc = np.empty((n, p), np.float32)
    units = n * (-(-w // tile)) * (-(-h // tile))
    isa = _isa(isa)
    extra = {} if blocks is None else {"blocks": blocks}

    def run(begin, end):
        ext.render_depth(
            sdf,
            skip,
            settings,
            poses,
            rays,
            w,
            h,
            tile,
            bundles,
            depth,
            acc,
            out_steps=steps,
            begin=begin,
            end=end,
            isa=isa,
            **extra,
        )

    threads = max(1, int(num_threads))
    if threads == 1 or n * p < 4096:
        run(0, units)
    else:
        # Several chunks per thread balance rays of unequal cost (near walls vs far).
        bounds = np.linspace(0, units, 4 * threads + 1).astype(np.int64)
        list(_pool(threads).map(run, bounds[:-1].tolist(), bounds[1:].tolist()))
    return depth, acc


def render_min_depth(
    sdf: Any,
    skip: Optional[np.ndarray],
    settings: MarchSettings,
    poses: npt.ArrayLike,
    rays: npt.ArrayLike,
    num_threads: int,
    image_shape: Sequence[int],
    tile: int,
    depth_min: float,
    depth_max: float,
    hit_opacity: float,
    bundles: Optional[np.ndarray] = None,
    isa: Optional[str] = None,
    group: int = 1,
    bound: Optional[npt.ArrayLike] = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per pose (or per group of poses), the minimum depth of its images, without rendering
    the images whole.

    The value equals `cbf.min_depth` of the image `render_depth` + `volume_render.finalize_depth`
    would give (depth_max where nothing is hit or beyond depth_max, 0 nearer than
    depth_min): tiles are rendered in order of their conservative start depth, which bounds
    every depth in the tile from below, and the search stops at the first tile whose bound
    reaches the best depth so far (see render_min_depth in _kernel/march_impl.h).

    With `group` > 1, consecutive poses [g * group, (g + 1) * group) (a rig's cameras at one
    candidate) are searched together: one best-so-far over the tiles of all their images, so
    a camera whose tiles cannot beat another camera's minimum renders nothing. With `bound`
    ((N / group,)), the search of group g starts from bound[g]: the result is
    min(bound[g], the group's minimum), exactly, and tiles and rays that can only reach
    depths at or beyond the bound are skipped.

    Args: as render_depth; tile > 1 is what makes the bounds useful.

    Returns:
        (N / group,) float32 minimum depths, (N / group,) int64 rays rendered per group.
    """
    ext = _require()
    original = sdf
    inputs = _render_inputs(sdf, skip, poses, rays, image_shape, tile, bundles)
    skip, blocks, poses, rays, h, w, tile, bundles = inputs[1:]
    group = int(group)
    n, bound = _pose_groups(poses.shape[0], group, bound)
    grouped = group > 1 or bound is not None
    if grouped and not _has_groups(ext):
        # An extension built before pose groups: the same numbers from per-pose searches.
        per_pose, rays_per_pose = render_min_depth(
            original,
            skip,
            settings,
            poses,
            rays,
            num_threads,
            (h, w),
            tile,
            depth_min,
            depth_max,
            hit_opacity,
            bundles,
            isa,
        )
        mins = per_pose.reshape(n, group).min(axis=1)
        if bound is not None:
            mins = np.minimum(mins, bound)
        return mins, rays_per_pose.reshape(n, group).sum(axis=1)
    extra: dict[str, Any] = {"group": group, "bound": bound} if grouped else {}
    if blocks is not None:
        extra["blocks"] = blocks
    limits = (float(depth_min), float(depth_max), float(hit_opacity))
    return _search_groups(ext, inputs, settings, limits, n, num_threads, _isa(isa), extra)


def _pose_groups(
    poses: int, group: int, bound: Optional[npt.ArrayLike]
) -> tuple[int, Optional[np.ndarray]]:
    """(groups, bound as the kernel takes it) of `poses` poses in groups of `group`; raises
    ValueError where they do not split or the bound is not one number per group."""
    if group < 1 or poses % group:
        raise ValueError(f"cannot split {poses} poses into groups of {group}")
    n = poses // group
    if bound is None:
        return n, None
    out = np.ascontiguousarray(bound, np.float32)
    if out.shape != (n,):
        raise ValueError(f"bound has shape {out.shape}; expected ({n},), one per group")
    if np.any(np.isnan(out)):
        raise ValueError("bound holds NaN")
    return n, out


def _search_groups(
    ext: Any,
    inputs: tuple,
    settings: MarchSettings,
    limits: tuple[float, float, float],
    n: int,
    num_threads: int,
    isa: str,
    extra: dict[str, Any],
) -> tuple[np.ndarray, np.ndarray]:
    """The kernel's min-depth search over n pose groups (`inputs`: `_render_inputs`'s; limits:
    depth_min, depth_max, hit_opacity): on this thread, or in chunks of whole groups on the
    pool. Returns (minima, rays rendered) per group."""
    sdf, skip, _, poses, rays, h, w, tile, bundles = inputs
    depth_min, depth_max, hit_opacity = limits
    mins = np.empty(n, np.float32)
    counts = np.zeros(n, np.int64)

    def run(begin: int, end: int) -> None:
        ext.render_min_depth(
            sdf,
            skip,
            settings,
            poses,
            rays,
            w,
            h,
            tile,
            bundles,
            depth_min,
            depth_max,
            hit_opacity,
            mins,
            out_rays=counts,
            begin=begin,
            end=end,
            isa=isa,
            **extra,
        )

    threads = max(1, min(int(num_threads), n))
    if threads == 1:
        run(0, n)
    else:
        # Whole groups per chunk; a few chunks per thread balance cheap and costly views.
        bounds = np.unique(np.linspace(0, n, min(n, 3 * threads) + 1).astype(np.int64))
        list(_pool(threads).map(run, bounds[:-1].tolist(), bounds[1:].tolist()))
    return mins, counts


def _has_groups(ext):
    """Whether the built extension's render_min_depth takes pose groups and bounds; the first
    time it does not, one WARNING says to rebuild it (the callers then search pose by pose)."""
    global _warned_groups
    fn = ext.render_min_depth
    if "group=" in (getattr(fn, "__text_signature__", None) or fn.__doc__ or ""):
        return True
    with _lock:
        if not _warned_groups:
            _warned_groups = True
            _log.warning(
                "the compiled render kernel predates pose groups: rig foresight "
                "searches each camera on its own (same values, slower). Rebuild it "
                "with `python setup.py build_ext --inplace` or reinstall the package."
            )
    return False


def chessboard_distance(active: npt.ArrayLike, cap: int) -> np.ndarray:
    """(nz, ny, nx) bool/uint8 array -> uint8 L-inf distance in cells to a nonzero cell."""
    ext = _require()
    active = np.ascontiguousarray(active, np.uint8)
    out = np.empty_like(active)
    ext.chessboard_distance(active, int(cap), out)
    return out


def block_slots(
    slot: np.ndarray,
    state: np.ndarray,
    solid: np.ndarray,
    blocks: npt.ArrayLike,
    shape: Sequence[int],
    truncation: float,
    band: float,
    closed: npt.ArrayLike,
    free_state: int,
) -> tuple[np.ndarray, np.ndarray]:
    """The 9^3 render slots (K, 9, 9, 9) float32 and 8^3 cell activities (K, 8, 8, 8) bool of
    the (K, 3) (bz, by, bx) `blocks` of a block grid (`blocks.RenderBlocks.from_grid`): slot /
    state its (nbz, nby, nbx) tables, solid its (S, 8, 8, 8) pool with unobserved vertices at
    -truncation, shape its (nx, ny, nz) vertices, closed its (3, 2) closed faces."""
    ext = _require()
    blocks = np.ascontiguousarray(blocks, np.int64).reshape(-1, 3)
    out = np.empty((len(blocks), 9, 9, 9), np.float32)
    active = np.empty((len(blocks), 8, 8, 8), np.uint8)
    ext.block_slots(
        np.ascontiguousarray(slot, np.int64),
        np.ascontiguousarray(state, np.uint8),
        np.ascontiguousarray(solid, np.float32),
        blocks,
        out,
        active,
        tuple(int(n) for n in shape),
        float(truncation),
        float(band),
        tuple(int(c) for c in np.asarray(closed, bool).reshape(-1)),
        int(free_state),
    )
    return out, active.view(bool)


def fuse_depth(
    sdf: np.ndarray,
    weight: np.ndarray,
    depth: npt.ArrayLike,
    X_WC: npt.ArrayLike,
    *,
    origin: Sequence[float] | np.ndarray,
    voxel_size: float,
    truncation: float,
    max_weight: float,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    depth_min: float,
    free_depth: float = 0.0,
    free_unseen_only: bool = False,
    offset: Optional[Sequence[int]] = None,
    full: Optional[Sequence[int]] = None,
    far: float = 0.0,
    isa: Optional[str] = None,
) -> None:
    """Fuses one z-depth frame ((h, w); inf / 0 invalid) seen from X_WC into `sdf` and
    `weight` ((nz, ny, nx) C-contiguous float32 arrays, updated in place): the running mean
    of the truncated projective distances, weights capped at max_weight. fx, fy, cx, cy: the
    frame's intrinsics (pixel centres at integer + 0.5). free_depth > 0: a pixel with no
    return (+inf) is free space (+truncation) up to that z-depth; with free_unseen_only, only
    for the vertices of weight 0. offset (i, j, k) and full (nx, ny, nz): the arrays are a
    tile of a grid of `full` vertices at `origin`, starting at its vertex `offset`; each of
    their vertices fuses exactly as it would in that grid (`nerf.block_fusion`). far > 0:
    the frame's farthest z-depth to fuse (`block_fusion.frustum_boxes`), which the kernel
    otherwise finds by scanning the image."""
    ext = _require()
    # free_depth only when asked: an extension built before it existed still fuses as before.
    extra: dict[str, Any] = {"free_depth": free_depth} if free_depth else {}
    if free_depth and free_unseen_only:
        extra["free_unseen_only"] = True
    if offset is not None or full is not None:
        nz, ny, nx = np.shape(sdf)
        extra["offset"] = tuple(int(v) for v in (offset if offset is not None else (0, 0, 0)))
        extra["full"] = tuple(int(v) for v in (full if full is not None else (nx, ny, nz)))
    if far:
        extra["far"] = float(far)
    try:
        ext.fuse_depth(
            sdf,
            weight,
            np.ascontiguousarray(depth, np.float32),
            np.ascontiguousarray(X_WC, np.float64),
            origin=tuple(map(float, origin)),
            voxel_size=voxel_size,
            truncation=truncation,
            max_weight=max_weight,
            fx=fx,
            fy=fy,
            cx=cx,
            cy=cy,
            depth_min=depth_min,
            isa=_isa(isa),
            **extra,
        )
    except TypeError as e:
        if extra and any(key in str(e) for key in extra):
            raise RuntimeError(
                f"the compiled kernel predates fuse_depth's {'/'.join(extra)}: "
                "rebuild it (python setup.py build_ext --inplace)"
            ) from None
        raise


def has_sparse_grad() -> bool:
    """Whether the compiled kernel has the sparse-gradient functions (`nerf.sparse_grad`;
    an extension built before them lacks them: training then keeps dense gradients)."""
    return available() and hasattr(_nskernel, "sparse_adam")


def grid_scatter(
    grad: np.ndarray,
    mark: np.ndarray,
    touched: np.ndarray,
    count: int,
    g: np.ndarray,
    grad_out: np.ndarray,
    grid: Optional[np.ndarray] = None,
    grad_g: Optional[np.ndarray] = None,
) -> int:
    """Adds the gradient of trilinear lookups at normalised coordinates g (N, 3) with output
    gradient grad_out (N, C) into the accumulator grad (C, nz, ny, nx), listing newly reached
    vertices in touched after its first `count`; with grid and grad_g (N, 3), also the
    gradient in g. Returns the new count (see `sparse_grad.GridGradient`)."""
    return _require().grid_scatter(grad, mark, touched, int(count), g, grad_out, grid, grad_g)


def index_scatter(
    grad: np.ndarray,
    mark: np.ndarray,
    touched: np.ndarray,
    count: int,
    index: npt.ArrayLike,
    values: np.ndarray,
) -> int:
    """Adds values (M, C) at flat vertex indices (M,) into the accumulator grad."""
    return _require().index_scatter(
        grad, mark, touched, int(count), np.ascontiguousarray(index, np.int64), values
    )


def sparse_adam(
    param: np.ndarray,
    m: np.ndarray,
    v: np.ndarray,
    grad: np.ndarray,
    mark: np.ndarray,
    touched: np.ndarray,
    count: int,
    *,
    lr: float,
    beta1: float,
    beta2: float,
    bias1: float,
    bias2: float,
    eps: float,
    lo: float = -np.inf,
    hi: float = np.inf,
) -> int:
    """Adam on the listed vertices' non-zero accumulated gradient entries of param (each
    clipped to [lo, hi]); clears the accumulator there. Returns the entries updated."""
    return _require().sparse_adam(
        param,
        m,
        v,
        grad,
        mark,
        touched,
        int(count),
        lr=lr,
        beta1=beta1,
        beta2=beta2,
        bias1=bias1,
        bias2=bias2,
        eps=eps,
        lo=float(lo),
        hi=float(hi),
    )


def has_block_lookup() -> bool:
    """Whether the compiled kernel has the block pool lookups (`block_field`; an extension
    built before them lacks them: the field then reads its pools with torch ops)."""
    return available() and hasattr(_nskernel, "block_lookup")


def block_lookup(
    pool: np.ndarray,
    slot: np.ndarray,
    points: np.ndarray,
    origin: Sequence[float],
    spacing: float,
    shape: Sequence[int],
    fill: float,
    outside: float,
    clamp: bool,
    *,
    want_index: bool = False,
    want_jac: bool = False,
) -> tuple[np.ndarray, Optional[np.ndarray], Optional[np.ndarray], Optional[np.ndarray]]:
    """Trilinear lookups of a (C, S, side, side, side) float32 block pool at (N, 3) float32
    points through the (nbz, nby, nbx) int64 slot table (see the C docstring): returns out
    (N, C), and (flat (N, 8) int64, weight (N, 8)) with `want_index`, jac (N, C, 3) with
    `want_jac` (None otherwise)."""
    n, channels = len(points), pool.shape[0]
    out = np.empty((n, channels), np.float32)
    flat = np.empty((n, 8), np.int64) if want_index else None
    weight = np.empty((n, 8), np.float32) if want_index else None
    jac = np.empty((n, channels, 3), np.float32) if want_jac else None
    _require().block_lookup(
        pool,
        slot,
        points,
        tuple(float(v) for v in origin),
        float(spacing),
        tuple(int(v) for v in shape),
        float(fill),
        float(outside),
        bool(clamp),
        out,
        flat,
        weight,
        jac,
    )
    return out, flat, weight, jac


def block_scatter(
    grad: np.ndarray,
    mark: np.ndarray,
    touched: np.ndarray,
    count: int,
    flat: np.ndarray,
    weight: np.ndarray,
    grad_out: npt.ArrayLike,
) -> int:
    """Adds the pool gradient of `block_lookup` (its flat indices and weights, the output's
    gradient (N, C)) into a sparse accumulator; returns the new count."""
    return _require().block_scatter(
        grad, mark, touched, int(count), flat, weight, np.ascontiguousarray(grad_out, np.float32)
    )
