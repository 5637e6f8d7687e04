"""The neural implicit map: an SDF field, its renderers, training and I/O.

Public API:
- `MapField`: the field's one interface (queries, unknown space, snapshots, training,
  growth, checkpoint), implemented by two storages:
  - `SdfGridField`, `FieldConfig`: one dense grid over the map's box;
  - `BlockSdfField` on a `BlockGrid`: sparse 8^3 voxel blocks near what was observed.
- `NerfMap`: field + scene identity + metadata + accelerated renderer; `NerfMap.cover`
  grows it past its build (`GrowthConfig`).
- `render_depth_full`, `render_depth_nice`: reference and NICE-style baseline renderers.
- `FastDepthRenderer`: the accelerated renderer (C kernel on CPU, PyTorch elsewhere).
- `build_map`, `ensure_map`, `BuildConfig`: pretraining from a Drake scan.
- `save_map`, `load_map`, `MapCheckpointError`: versioned checkpoints.
- `NerfPredictor`: NSPredict (tracking and online mapping are `nerfcbf_drake.slam`).
"""

from typing import Any

from nerfcbf_drake.nerf.block_field import BlockSdfField
from nerfcbf_drake.nerf.blocks import BlockGrid
from nerfcbf_drake.nerf.checkpoint import MapCheckpointError, load_map, save_map
from nerfcbf_drake.nerf.depth_renderer import FastDepthRenderer, FastRenderConfig
from nerfcbf_drake.nerf.field import FieldConfig, SdfGridField
from nerfcbf_drake.nerf.map import GrowthConfig, NerfMap
from nerfcbf_drake.nerf.map_field import MapField
from nerfcbf_drake.nerf.predictor import NerfPredictor
from nerfcbf_drake.nerf.volume_render import render_depth_full, render_depth_nice

__all__ = [
    "BlockGrid",
    "BlockSdfField",
    "FastDepthRenderer",
    "FastRenderConfig",
    "FieldConfig",
    "GrowthConfig",
    "MapCheckpointError",
    "MapField",
    "NerfMap",
    "NerfPredictor",
    "SdfGridField",
    "build_map",
    "ensure_map",
    "load_map",
    "render_depth_full",
    "render_depth_nice",
    "save_map",
]


def build_map(*args: Any, **kwargs: Any) -> NerfMap:
    """See nerfcbf_drake.nerf.build.build_map (imported lazily: it pulls in Drake rendering)."""
    from nerfcbf_drake.nerf.build import build_map as _build

    return _build(*args, **kwargs)


def ensure_map(*args: Any, **kwargs: Any) -> NerfMap:
    """See nerfcbf_drake.nerf.build.ensure_map."""
    from nerfcbf_drake.nerf.build import ensure_map as _ensure

    return _ensure(*args, **kwargs)
