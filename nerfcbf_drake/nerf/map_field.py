"""The one interface of the map's field, whichever storage holds it.

Two storages implement `MapField`: `field.SdfGridField`, one dense grid over the map's box
(its observed mask kept beside it, in `NerfMap.observed`), and `block_field.BlockSdfField`,
sparse 8^3 blocks over a `blocks.BlockGrid` (observed bits in the blocks). Everything that
reads or writes a map -- the renderer and the min-depth query (`render_snapshot`), training
(`MapTrainer`), keyframe fusion and tracking (`slam.core`), the map's growth past its build
(`NerfMap.cover`) and checkpoint I/O -- goes through these methods and never asks which
storage it holds. Two storages stay because sparse blocks cost the shipped dense Room1 map
measurably (docs/nerf_map.md, "One field interface, two storages").

Per-storage state that lives beside the field (the dense map's observed mask) is passed in
as `observed`: None for a field that keeps it itself.
"""

from typing import TYPE_CHECKING, Any, Callable, ClassVar, Optional, Protocol

import numpy as np
import torch

if TYPE_CHECKING:  # Annotations only.
    from nerfcbf_drake.nerf.blocks import RenderBlocks


class CheckpointMismatch(ValueError):
    """A checkpoint's entries do not agree with each other (`MapField.from_checkpoint`)."""


# The interface names the types of the modules that implement and call it (FieldConfig,
# FastRenderConfig, TrainConfig, NerfMap) as `Any`: importing them here, even for type
# checking only, would make those modules and this one import each other.
Config = Any


class RenderSnapshot(Protocol):
    """A consistent, read-only copy of a field for readers (`FastDepthRenderer`): what the C
    kernel marches (`kernel_grid`) and what tracking and the unknown-space checks read."""

    origin: torch.Tensor  # (3,) world position of the snapshot's vertex (0, 0, 0).
    band: float  # SDF below which a cell is active (m).
    skip_cells: Optional[int]  # Cells the skip update visited (None: a full rebuild).

    @property
    def kernel_grid(self) -> tuple:
        """(sdf, skip) as the C kernel takes them: dense arrays, or (`RenderBlocks`, None)."""
        ...

    @property
    def has_observed(self) -> bool:
        """Whether the snapshot tells observed from unobserved space."""
        ...

    @property
    def blocks(self) -> Optional["RenderBlocks"]:
        """The render blocks the C kernel reads, or None: the dense arrays."""
        ...

    @property
    def field_sdf(self) -> Optional[torch.Tensor]:
        """A dense copy of the SDF as the field holds it (None on blocks)."""
        ...

    @property
    def field_view(self) -> Any:
        """The block field the snapshot reads (None for a dense field)."""
        ...

    def field_sdf_at(self, points: torch.Tensor) -> torch.Tensor:
        """The SDF as the field holds it (no solid stand-ins) at (..., 3) world points;
        differentiable in the points (tracking aligns to it)."""
        ...

    def observed_weight(self, points: torch.Tensor) -> torch.Tensor:
        """(N,) trilinear share of observed vertices around (N, 3) world points."""
        ...

    def cameras_in_solid(self, X_WC: np.ndarray) -> np.ndarray:
        """(N,) bool: camera centres of (N, 4, 4) poses where the rendered SDF is solid."""
        ...


class Growth(Protocol):
    """What one `MapGrowth.cover` changed, for the state kept per vertex beside the field
    (fusion weights, the optimiser's moments) to follow it."""

    # Whether readers need a new snapshot at once (a dense map's window moved: its last
    # snapshot shows the old window); False: the last snapshot stays a consistent view of
    # the map before the growth, and the next commit shows what it gained (unknown space).
    commit_now: bool

    def carry(self, values: torch.Tensor, colour: bool = False) -> torch.Tensor:
        """A (1, C, ...) per-vertex tensor of the SDF grid (`colour`: of the colour grid) as
        it reads after the growth: moved with a window, or `values` itself where the
        storage kept every vertex in place (new ones start at zero)."""
        ...


class MapGrowth(Protocol):
    """How a map grows past its build (`NerfMap.cover`)."""

    def needs(self, lo: np.ndarray, hi: np.ndarray) -> bool:
        """Whether `cover(lo, hi)` would change the map (cheap: reads the grid's bounds
        only, no lock needed by the one thread that grows the map)."""
        ...

    def cover(self, lo: np.ndarray, hi: np.ndarray) -> Optional[Growth]:
        """Makes the map hold the world box lo .. hi as far as the scene's bounds reach;
        what it gains is unknown (solid to renders) until a frame observes it. Returns the
        `Growth`, or None where the map already held the box (or cannot grow there)."""
        ...


class KeyframeFusion(Protocol):
    """Online fusion of keyframes into a map (`NerfSlamCore`; the caller holds its lock)."""

    def fuse(
        self, depth: np.ndarray, X_WC: np.ndarray, camera_config: Any, free_depth: float
    ) -> None:
        """Fuses one (h, w) z-depth keyframe at pose `X_WC` into the SDF and marks what it
        observed (`free_depth` as in `train.fuse_frames`; no-return pixels open only what
        nothing observed)."""
        ...

    def assume_free(self, near: torch.Tensor, start: tuple[int, int, int]) -> int:
        """Marks the unobserved vertices of the (nz, ny, nx) bool box `near`, whose first
        vertex is `start` (x, y, z indices), as observed free space (+truncation, fusion
        weight 0); returns how many."""
        ...

    def follow(self, growth: Growth) -> None:
        """Carries the fusion's per-vertex state along a `Growth` of the map."""
        ...


class MapField(Protocol):
    """The map's learned field: SDF, colour, unknown space, snapshots, training, growth and
    checkpoint, whatever its storage (see the module docstring)."""

    storage: ClassVar[str]  # The checkpoint's storage tag ("dense", "blocks").
    config: Config  # field.FieldConfig
    origin: torch.Tensor  # (3,) world position of vertex (0, 0, 0).
    sdf: torch.nn.Parameter  # The SDF parameter the trainer's optimiser steps.
    color_grid: torch.nn.Parameter  # The colour features the trainer's optimiser steps.
    decoder: torch.nn.Module  # Colour features -> RGB.
    construct_bounds: tuple  # (lo, hi) lists the field was built over (before padding).

    @property
    def device(self) -> torch.device: ...

    @property
    def grid_shape(self) -> tuple:
        """(nx, ny, nz) vertex counts of the (virtual) SDF grid."""
        ...

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of the SDF grid in metres (float64)."""
        ...

    # -- queries ---------------------------------------------------------------------
    def query_sdf(self, points: torch.Tensor) -> torch.Tensor: ...

    def query_density(self, points: torch.Tensor) -> torch.Tensor: ...

    def query_color(self, points: torch.Tensor) -> torch.Tensor: ...

    def frozen_sdf(self) -> Callable[[torch.Tensor], torch.Tensor]:
        """The SDF of a frozen copy of the field (taken now), as a function of (..., 3) world
        points differentiable in the points only: for a reader that must not see the field
        change under it while another thread trains it (the density baselines)."""
        ...

    # -- unknown space ---------------------------------------------------------------
    def has_observed(self, observed: Optional[torch.Tensor]) -> bool:
        """Whether the map tells observed from unobserved space (`observed`: the map's
        mask beside the field, for a storage that keeps none itself)."""
        ...

    def observed_fraction(self, observed: Optional[torch.Tensor]) -> float:
        """Share of the grid's vertices that are observed."""
        ...

    # -- readers ---------------------------------------------------------------------
    def render_snapshot(
        self,
        config: Config,  # depth_renderer.FastRenderConfig
        observed: Optional[torch.Tensor],
        closed_faces: Optional[np.ndarray],
        previous: Optional[RenderSnapshot],
        freeze: bool,
        backend: Callable[[], str],
    ) -> RenderSnapshot:
        """A snapshot for the renderer (`backend()`: "c" or "torch", what it will march with;
        asked only where the snapshot depends on it): unobserved space and the
        closed faces solid; `previous` (the last snapshot of this field) lets it rebuild
        only what changed; `freeze`: the snapshot must be a copy (a writer changes the
        field in place)."""
        ...

    # -- training --------------------------------------------------------------------
    def check_trainable(self, config: Config) -> None:
        """Raises ValueError for a training configuration this field cannot train."""
        ...

    def train_config(self, config: Config, online: bool) -> Config:
        """`config` as this field trains it, in a build or (`online`) on keyframes."""
        ...

    def eikonal_values(
        self,
        n: int,
        generator: torch.Generator,
        near: Optional[torch.Tensor] = None,
        reach: int = 3,
    ) -> torch.Tensor:
        """(7, n) SDF values of n random vertices and their six neighbours (+x, -x, +y,
        -y, +z, -z), differentiable in the field (the eikonal term): around the (P, 3)
        world points `near` (within `reach` voxels) where given."""
        ...

    def clamp_(self) -> None:
        """Keeps the SDF inside the truncation band (after dense optimiser steps)."""
        ...

    # -- growth and fusion -----------------------------------------------------------
    def grower(self, nerf_map: Any) -> MapGrowth:
        """How `nerf_map`, holding this field, grows past its build."""
        ...

    def keyframe_fusion(
        self, nerf_map: Any, prior_weight: float, max_weight: float, fuse: bool
    ) -> KeyframeFusion:
        """Online keyframe fusion into `nerf_map` (`prior_weight`: the fusion weight each
        vertex the map observed before counts for; `fuse` False: keyframes only mark what
        they observed, where the storage allows)."""
        ...

    # -- checkpoint ------------------------------------------------------------------
    def checkpoint_state(self, observed: Optional[torch.Tensor]) -> dict:
        """The checkpoint entries of this storage (`storage`, grid geometry, `state_dict`,
        observed bits), plain containers and CPU tensors."""
        ...

    @classmethod
    def from_checkpoint(
        cls, payload: dict, device: str
    ) -> tuple["MapField", Optional[torch.Tensor]]:
        """(field, observed mask beside it or None) of a checkpoint `checkpoint_state` wrote
        (validated: ValueError, KeyError or `MapCheckpointError` where it does not agree)."""
        ...
