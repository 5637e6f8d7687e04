"""TSDF fusion into sparse voxel blocks.

`train.fuse_frames` fuses into the dense grid of the map's whole box: 8 bytes per vertex for
the SDF and weights alone, however much of the box is air. `fuse_blocks` fuses the same frames
into a `blocks.BlockGrid`, whose memory follows the observed surface: the box is cut into
tiles of `tile` x `tile` x `tile` blocks, and each tile that a frame's frustum reaches is
unpacked into a dense scratch tile, fused with the C kernel (every frame whose frustum box
reaches it, in frame order) and packed back. A block then stays *unknown* if no vertex of it
was observed, becomes *free* if all of it is observed empty space (+truncation, one weight
kept per block: the least), and is *allocated* otherwise (its SDF, observed bits and weights
in the pools).

The kernel computes each vertex of a tile as it does in the dense grid (the tile's `offset`
in the full grid, `kernel.fuse_depth`), so one `fuse_blocks` call holds, at every observed
vertex, bit for bit the SDF and weight of `fuse_frames` over the same frames, and observes the
same vertices (tested). Continuing into a grid fused before is exact in allocated blocks; in a
free block each vertex resumes from the block's least weight.

Tiles are independent, so two threads fuse two tiles at once (the kernel releases the GIL);
peak memory is the pools plus one scratch tile per thread and one being packed.
"""

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np
import torch
from tqdm import tqdm

from nerfcbf_drake.nerf import kernel
from nerfcbf_drake.nerf.blocks import BLOCK, FREE, BlockGrid
from nerfcbf_drake.nerf.train import Frames
from nerfcbf_drake.sensing.camera import PinholeCameraConfig

DEFAULT_TILE = 8  # blocks per tile edge: 64 vertices (2.6 m at 4 cm), 2 MB of scratch.


@dataclass
class FusionStats:
    """What a `fuse_blocks` call did."""

    frames: int
    tiles: int  # tiles some frame's frustum box reached.
    calls: int  # (tile, frame) pairs fused.
    new_blocks: int  # blocks allocated.


def frustum_boxes(
    depths: Frames,
    poses: Frames,
    camera_config: PinholeCameraConfig,
    truncation: float,
    free_depth: float = 0.0,
    fars: Optional[np.ndarray] = None,
) -> np.ndarray:
    """(N, 2, 3) world boxes of the vertices each frame's fusion can change (the C kernel's
    frustum box: to the farthest valid depth, or `free_depth` where a pixel returned nothing,
    plus one truncation); an all-invalid frame gets an empty box (lo > hi). `fars`: an
    (N,) array to receive that far z-depth of each frame."""
    c = camera_config
    out = np.empty((len(depths), 2, 3))
    fars = np.zeros(len(depths)) if fars is None else fars
    corners = np.array(
        [
            [(u - c.cx) / c.fx, (v - c.cy) / c.fy, 1.0]
            for u in (0.0, c.width)
            for v in (0.0, c.height)
        ]
    )
    for n, (depth, X) in enumerate(zip(depths, poses)):
        d = np.asarray(depth, np.float32)
        finite = d[np.isfinite(d)]
        far = float(finite.max()) if finite.size else 0.0
        if free_depth > 0 and np.isposinf(d).any():
            far = max(far, float(free_depth))
        far = max(far, 0.0)
        if far <= 0:
            out[n] = [[np.inf] * 3, [-np.inf] * 3]
            continue
        far += truncation
        fars[n] = far
        X = np.asarray(X, np.float64)
        pts = np.vstack([X[:3, 3], X[:3, 3] + (corners * far) @ X[:3, :3].T])
        out[n] = [pts.min(0), pts.max(0)]
    return out


def _tiles_of_frames(grid, boxes, tile, poses, camera_config, fars):
    """{(tz, ty, tx): [frame indices, in order]} of the tiles each frame's fusion can change:
    those its frustum box reaches (one vertex of slack on each side: the kernel's box rounds
    outward) whose vertices do not all lie outside one of the frustum's planes (behind the
    near plane, beyond `fars`, or past a side of the image: the kernel skips such vertices)."""
    origin = grid.origin.cpu().numpy().astype(np.float64)
    vox = grid.voxel_size
    shape = np.array(grid.shape)  # (nx, ny, nz)
    side = tile * BLOCK
    n_tiles = -(-shape // side)
    c = camera_config
    # Side planes: u = fx x / z + cx in [0, w) and v likewise, i.e. x / z in [u0, u1].
    u0, u1 = -c.cx / c.fx, (c.width - c.cx) / c.fx
    v0, v1 = -c.cy / c.fy, (c.height - c.cy) / c.fy
    unit = np.array([[dx, dy, dz] for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)], float)
    slack = 1e-6 + 1e-9 * float(np.abs(origin).max() + vox * shape.max())
    tiles = {}
    for f, (lo, hi) in enumerate(boxes):
        if not np.all(lo <= hi):
            continue
        a = np.floor((lo - origin) / vox) - 1
        b = np.ceil((hi - origin) / vox) + 1
        if np.any(b < 0) or np.any(a > shape - 1):
            continue
        a = np.clip(a, 0, shape - 1).astype(np.int64)
        b = np.clip(b, 0, shape - 1).astype(np.int64)
        t0, t1 = a // side, np.minimum(b // side, n_tiles - 1)
        tz, ty, tx = np.meshgrid(*(np.arange(t0[d], t1[d] + 1) for d in (2, 1, 0)), indexing="ij")
        cand = np.stack([tx.ravel(), ty.ravel(), tz.ravel()], -1)  # (C, 3) x y z tiles
        # Each candidate tile's vertex box, corners in the camera frame.
        v_lo = cand * side
        v_hi = np.minimum(v_lo + side - 1, shape - 1)
        corners = origin + vox * (v_lo[:, None] + unit * (v_hi - v_lo)[:, None])
        X = np.asarray(poses[f], np.float64)
        p = (corners - X[:3, 3]) @ X[:3, :3]  # (C, 8, 3): R^T (p - t).
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        outside = (
            (z <= c.depth_min + slack).all(-1)
            | (z > fars[f] + slack).all(-1)
            | (x < u0 * z - slack).all(-1)
            | (x > u1 * z + slack).all(-1)
            | (y < v0 * z - slack).all(-1)
            | (y > v1 * z + slack).all(-1)
        )
        for tx_, ty_, tz_ in cand[~outside]:
            tiles.setdefault((int(tz_), int(ty_), int(tx_)), []).append(f)
    return tiles


def fuse_blocks(
    grid: BlockGrid,
    depths: Frames,
    poses: Frames,
    camera_config: PinholeCameraConfig,
    *,
    max_weight: float = 64.0,
    free_depth: float = 0.0,
    free_unseen_only: bool = False,
    tile: int = DEFAULT_TILE,
    threads: int = 2,
    progress: bool = False,
) -> FusionStats:
    """Projective truncated-SDF fusion of depth frames into `grid` (in place), as
    `train.fuse_frames` does into a dense grid (its arguments; module docstring).

    Args:
        grid: BlockGrid on the CPU; its pools grow by the blocks the frames reach.
        depths: (N, h, w) z-depth images (inf / 0 invalid).
        poses: (N, 4, 4) camera poses X_WC.
        camera_config: intrinsics of the frames.
        tile: blocks per tile edge (scratch memory: 8 bytes x (8 tile)^3 per thread).
        threads: tiles fused at once.
        progress: a tqdm bar over the tiles.
    """
    _check_fusion(grid, depths, poses, tile, threads)
    grid.ensure_weights()  # Dropped after a build: 1 per observed vertex.
    fars = np.zeros(len(depths))
    boxes = frustum_boxes(depths, poses, camera_config, grid.truncation, free_depth, fars)
    tiles = _tiles_of_frames(grid, boxes, tile, poses, camera_config, fars)
    c = camera_config
    settings = dict(
        origin=tuple(float(v) for v in grid.origin.cpu().numpy().astype(np.float64)),
        voxel_size=grid.voxel_size,
        truncation=grid.truncation,
        max_weight=float(max_weight),
        fx=c.fx,
        fy=c.fy,
        cx=c.cx,
        cy=c.cy,
        depth_min=c.depth_min,
        free_depth=float(free_depth),
        free_unseen_only=free_unseen_only,
        full=grid.shape,
    )
    frames = (
        [np.ascontiguousarray(d, np.float32) for d in depths],
        [np.ascontiguousarray(X, np.float64) for X in poses],
        fars,
    )
    before = grid.allocated
    _fuse_tiles(grid, tiles, tile, frames, settings, threads, progress)
    return FusionStats(
        frames=len(depths),
        tiles=len(tiles),
        calls=sum(len(v) for v in tiles.values()),
        new_blocks=grid.allocated - before,
    )


def _check_fusion(grid: BlockGrid, depths: Frames, poses: Frames, tile: int, threads: int) -> None:
    """Raises for what `fuse_blocks` cannot do: a grid off the CPU, no compiled kernel, bad
    tile or thread counts, as many poses as depth images."""
    if grid.device.type != "cpu":
        raise ValueError(f"fuse_blocks: the block grid must be on the CPU, not {grid.device}")
    if not kernel.available():
        raise RuntimeError(
            "fuse_blocks needs the compiled kernel (python setup.py build_ext --inplace)"
        )
    if tile < 1 or threads < 1:
        raise ValueError(f"fuse_blocks: tile and threads must be >= 1, got {tile}, {threads}")
    if len(depths) != len(poses):
        raise ValueError(f"fuse_blocks: {len(depths)} depth images but {len(poses)} poses")


def _fuse_tiles(
    grid: BlockGrid,
    tiles: dict[tuple[int, int, int], list[int]],
    tile: int,
    frames: tuple[list[np.ndarray], list[np.ndarray], np.ndarray],
    settings: dict[str, Any],
    threads: int,
    progress: bool,
) -> None:
    """Fuses each tile's frames (`frames`: depths, poses and far z-depths) into a scratch tile
    on `threads` threads and packs the tiles back into `grid` in key order (`settings`: the
    kernel's, `kernel.fuse_depth`)."""
    depths, poses, fars = frames
    nbx, nby, nbz = grid.block_shape

    def block_range(key: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
        b0 = np.array(key) * tile  # (bz, by, bx)
        b1 = np.minimum(b0 + tile, (nbz, nby, nbx))
        return b0, b1

    def fuse_tile(key: tuple[int, int, int]) -> tuple[tuple, np.ndarray, np.ndarray]:
        b0, b1 = block_range(key)
        sdf, weight = _unpack(grid, b0, b1)
        offset = (int(b0[2]) * BLOCK, int(b0[1]) * BLOCK, int(b0[0]) * BLOCK)
        for f in tiles[key]:
            kernel.fuse_depth(
                sdf, weight, depths[f], poses[f], offset=offset, far=fars[f], **settings
            )
        return key, sdf, weight

    keys = sorted(tiles)
    bar = tqdm(total=len(keys), desc="fuse (blocks)", disable=not progress)
    try:
        with ThreadPoolExecutor(max_workers=threads) as pool:
            # Bounded look-ahead: at most `threads` tiles fusing and one being packed.
            pending = [pool.submit(fuse_tile, k) for k in keys[:threads]]
            n = threads
            while pending:
                key, sdf, weight = pending.pop(0).result()
                if n < len(keys):
                    pending.append(pool.submit(fuse_tile, keys[n]))
                    n += 1
                _pack(grid, *block_range(key), sdf, weight)
                bar.update(1)
    finally:
        bar.close()


def _unpack(grid, b0, b1):
    """Dense (nz, ny, nx) float32 SDF and weights of blocks b0 .. b1 - 1 ((bz, by, bx)), as
    the dense grid holds them: +truncation and weight 0 where nothing was observed."""
    nb = b1 - b0
    t = grid.truncation
    sz = (slice(b0[0], b1[0]), slice(b0[1], b1[1]), slice(b0[2], b1[2]))
    slot = grid.slot[sz].numpy()
    state = grid.state[sz].numpy()
    sdf = np.full((*nb, BLOCK, BLOCK, BLOCK), t, np.float32)
    weight = np.zeros((*nb, BLOCK, BLOCK, BLOCK), np.float32)
    free = state == FREE
    weight[free] = grid.block_weight[sz].numpy()[free][:, None, None, None]
    have = slot >= 0
    if have.any():
        s = torch.as_tensor(slot[have])
        sdf[have] = grid.sdf[s].numpy()
        weight[have] = grid.weight[s].numpy()
    # (bz, by, bx, 8, 8, 8) -> (nz, ny, nx), C order for the kernel.
    shape = tuple(int(n) * BLOCK for n in nb)
    return (
        np.ascontiguousarray(sdf.transpose(0, 3, 1, 4, 2, 5).reshape(shape)),
        np.ascontiguousarray(weight.transpose(0, 3, 1, 4, 2, 5).reshape(shape)),
    )


def _pack(grid, b0, b1, sdf, weight):
    """Writes a fused scratch tile back into the grid's blocks b0 .. b1 - 1, allocating what
    now holds a surface or a mix of observed and unobserved vertices (`BlockGrid.from_dense`'s
    rule) and marking what is all observed empty space free."""
    nb = b1 - b0
    t = grid.truncation
    # Vertices past the grid's last one (the last blocks' overhang) are never fused or read.
    nx, ny, nz = grid.shape
    real = np.zeros(sdf.shape, bool)
    real[: nz - b0[0] * BLOCK, : ny - b0[1] * BLOCK, : nx - b0[2] * BLOCK] = True

    def blocks(a):
        return a.reshape(nb[0], BLOCK, nb[1], BLOCK, nb[2], BLOCK).transpose(0, 2, 4, 1, 3, 5)

    sb, wb, rb = blocks(sdf), blocks(weight), blocks(real)
    obs = (wb > 0) & rb
    any_obs = obs.reshape(*nb, -1).any(-1)
    any_unobs = (~obs & rb).reshape(*nb, -1).any(-1)
    near = (obs & (sb < t)).reshape(*nb, -1).any(-1)
    sz = (slice(b0[0], b1[0]), slice(b0[1], b1[1]), slice(b0[2], b1[2]))
    state = grid.state[sz]
    has = (grid.slot[sz] >= 0).numpy()
    alloc = near | (any_obs & any_unobs) | has  # An allocated block keeps its slot.
    free = any_obs & ~alloc
    if free.any():
        least = np.where(rb, wb, np.inf).reshape(*nb, -1).min(-1)
        grid.block_weight[sz][torch.as_tensor(free)] = torch.as_tensor(least[free])
        state[torch.as_tensor(free)] = FREE
    idx = np.argwhere(alloc)
    if len(idx):
        keys = idx + b0
        slots = grid.allocate(keys[:, ::-1].copy())  # allocate takes (bx, by, bz).
        s = slots.numpy()
        sel = tuple(idx.T)
        grid.sdf.numpy()[s] = sb[sel]
        grid.weight.numpy()[s] = wb[sel]
        grid.observed.numpy()[s] = obs[sel] | ~rb[sel]  # Overhang reads as observed free.
