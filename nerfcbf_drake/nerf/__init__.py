"""The neural implicit map: an SDF grid field, its renderers, training and I/O.

Public API:
- `SdfGridField`, `FieldConfig`: the field (sdf / density / colour queries).
- `NerfMap`: field + scene identity + metadata + accelerated renderer.
- `render_depth_full`, `render_depth_nice`: reference and NICE-style baseline renderers.
- `FastDepthRenderer`: the accelerated renderer (C kernel on CPU, PyTorch elsewhere).
- `build_map`, `ensure_map`, `BuildConfig`: pretraining from a Drake scan.
- `save_map`, `load_map`, `MapCheckpointError`: versioned checkpoints.
- `NerfPredictor`: NSPredict (tracking and online mapping are `nerfcbf_drake.slam`).
"""

from nerfcbf_drake.nerf.checkpoint import MapCheckpointError, load_map, save_map
from nerfcbf_drake.nerf.depth_renderer import FastDepthRenderer, FastRenderConfig
from nerfcbf_drake.nerf.field import FieldConfig, SdfGridField
from nerfcbf_drake.nerf.map import NerfMap
from nerfcbf_drake.nerf.predictor import NerfPredictor
from nerfcbf_drake.nerf.volume_render import render_depth_full, render_depth_nice

__all__ = [
    "FastDepthRenderer",
    "FastRenderConfig",
    "FieldConfig",
    "MapCheckpointError",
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


def build_map(*args, **kwargs):
    """See nerfcbf_drake.nerf.build.build_map (imported lazily: it pulls in Drake rendering)."""
    from nerfcbf_drake.nerf.build import build_map as _build

    return _build(*args, **kwargs)


def ensure_map(*args, **kwargs):
    """See nerfcbf_drake.nerf.build.ensure_map."""
    from nerfcbf_drake.nerf.build import ensure_map as _ensure

    return _ensure(*args, **kwargs)
