"""Which space the map has observed: unknown space is occupied, not free.

An untrained vertex of the SDF grid holds +truncation (free space), so a render through space
no training frame ever saw would read "nothing there" -- the unsafe answer. The map therefore
keeps an *observed* grid (one bool per SDF vertex): a vertex is observed when a depth frame's
ray passed through it or ended near it, i.e. exactly the vertices projective fusion updates
(in a frame's frustum, in front of the measured surface or less than one truncation behind it;
pixels with no return give no evidence). Before a renderer is built (`NerfMap.commit`) the
SDF of every unobserved vertex is set to -truncation (solid; `depth_renderer.solid_unobserved`), so
the unchanged renderer and
min-depth query stop a ray at the boundary of the observed space, as at an obstacle. Online
mapping carves each keyframe into the grid, so the region opens up as the robot observes it.
"""

from typing import Optional, Sequence

import numpy as np
import torch

from nerfcbf_drake.nerf.train import DenseGrid, Frames, fuse_frames
from nerfcbf_drake.sensing.camera import PinholeCameraConfig


def observed_from_frames(
    field: DenseGrid,
    depths: Frames,
    poses: Frames,
    camera_config: PinholeCameraConfig,
    observed: Optional[torch.Tensor] = None,
    free_depth: float = 0.0,
) -> torch.Tensor:
    """Vertices of `field`'s SDF grid that depth frames observed, OR-ed into `observed`.

    Fuses the frames into a scratch grid of the same shape (the field itself is untouched)
    and reads which vertices the fusion updated.

    Args:
        field: a dense `field.SdfGridField` (only its grid geometry is used).
        depths: (N, h, w) z-depth frames (inf / 0: no evidence).
        poses: (N, 4, 4) camera poses X_WC.
        camera_config: the frames' intrinsics.
        observed: optional (nz, ny, nx) bool tensor to extend.
        free_depth: > 0: a pixel with no return (+inf) observes free space up to this z-depth
            (`train.fuse_frames`).

    Returns:
        (nz, ny, nx) bool tensor on the field's device.
    """
    lo, hi = field.construct_bounds
    scratch = type(field)(lo, hi, field.config, device=field.device)
    scratch.origin.copy_(field.origin)  # Where the map's window is now (`nerf.window`).
    weights = fuse_frames(
        scratch,
        np.asarray(depths, np.float32),
        np.asarray(poses),
        camera_config,
        max_weight=1.0,
        free_depth=free_depth,
    )
    seen = weights > 0
    return seen if observed is None else (observed.to(seen.device) | seen)


def pack_observed(observed: torch.Tensor) -> tuple[torch.Tensor, list[int]]:
    """(nz, ny, nx) bool tensor -> (uint8 bit-packed tensor, shape list) for a checkpoint."""
    bits = np.packbits(observed.detach().cpu().numpy().reshape(-1))
    return torch.from_numpy(bits), list(observed.shape)


def unpack_observed(bits: torch.Tensor, shape: Sequence[int]) -> torch.Tensor:
    """Inverse of `pack_observed`."""
    n = int(np.prod(shape))
    flat = np.unpackbits(bits.cpu().numpy().astype(np.uint8))[:n]
    if flat.size != n:
        raise ValueError(f"observed grid has {flat.size} bits, expected {n}")
    return torch.from_numpy(flat.astype(bool).reshape(shape))
