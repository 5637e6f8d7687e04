"""Versioned map checkpoints: save, load, validate.

A checkpoint is a gzip-compressed `torch.save` file (an uncompressed one, as written before
2026-12-22, loads too) holding only plain containers and tensors (so it loads with
`weights_only=True`, no pickled code):

    format: "nerfcbf_drake.nerf_map", version: FORMAT_VERSION,
    field_config: dict (FieldConfig), origin / grid shapes,
    state_dict: the field's tensors,
    observed (optional): the observed grid, bit-packed uint8, and observed_shape
        (`nerf.observed`; a map saved without one renders as if all space were observed),
    checksum: SHA-256 over every other entry: the tensors' bytes and the canonical JSON of
        the rest (so a flipped byte or an edited `beta` in the field config is refused),
    scene: {name, file, sha256, bounds_lo, bounds_hi},
    metadata: {training time, held-out depth L1, scan size, ...}.

A map on sparse blocks (a block build, `block_field.BlockSdfField`) is saved with
`storage: "blocks"`, its block grid's origin and shape, and as tensors the block table
(slot, state, free-block weight), the pool of allocated blocks (SDF, observed bits packed)
and, where the field keeps colour, its colour pool and decoder (`color_grid`, `decoder.*`; a
block checkpoint written before colour was kept loads geometry only); its fusion weights are
not kept (a loaded map resumes fusion at 1 per observed vertex).

Loading raises `MapCheckpointError` with a message that says what is wrong and what to do:
an unreadable or truncated file, another format, another version, a checksum mismatch, or a
map built for a scene whose bounds do not overlap the one given (a map built for another version
of the same scene, e.g. before a box was put down, loads with a warning naming both).
`MapCheckpointError` is a `UserError` (the
command-line tools print it as one line) and, as before, a `RuntimeError`.
"""

import dataclasses
import gzip
import hashlib
import io
import json
import logging
from pathlib import Path

import numpy as np
import torch

from nerfcbf_drake.errors import UserError
from nerfcbf_drake.nerf.block_field import BlockSdfField
from nerfcbf_drake.nerf.blocks import BLOCK, BlockGrid
from nerfcbf_drake.nerf.field import FieldConfig, SdfGridField
from nerfcbf_drake.nerf.map import NerfMap, scene_info
from nerfcbf_drake.nerf.observed import pack_observed, unpack_observed

LOGGER = logging.getLogger(__name__)
FORMAT_NAME = "nerfcbf_drake.nerf_map"
FORMAT_VERSION = 2  # 2: the checksum covers the config and metadata too, not only tensors.
GZIP_MAGIC = b"\x1f\x8b"


class MapCheckpointError(UserError, RuntimeError):
    """A map checkpoint cannot be used (corrupt, wrong version, or for another scene)."""


def _checksum(payload):
    """SHA-256 over the tensors' bytes and the canonical JSON of every other entry."""
    h = hashlib.sha256()
    state_dict = payload["state_dict"]
    for key in sorted(state_dict):
        h.update(key.encode())
        h.update(state_dict[key].detach().cpu().contiguous().numpy().tobytes())
    if "observed" in payload:
        h.update(b"observed")
        h.update(payload["observed"].detach().cpu().contiguous().numpy().tobytes())
    rest = {k: v for k, v in payload.items() if k not in ("state_dict", "checksum", "observed")}
    h.update(json.dumps(rest, sort_keys=True).encode())
    return h.hexdigest()


def _block_payload(nerf_map):
    """The entries of a map on sparse blocks (`block_field.BlockSdfField`): the block grid's
    tables and its pool of allocated blocks (SDF, observed bits), not its fusion weights (a
    loaded map resumes fusion at weight 1 per observed vertex, `BlockGrid.from_dense`'s
    convention)."""
    field = nerf_map.field
    g = field.grid
    state = {
        "slot": g.slot.cpu().to(torch.int32).clone(),
        "state": g.state.cpu().clone(),
        "block_weight": g.block_weight.cpu().clone(),
        "sdf": g.sdf.detach().cpu().clone(),
    }
    if field.has_color:
        state["color_grid"] = field.color_pool().cpu().clone()
        state.update(
            {
                f"decoder.{k}": v.detach().cpu().clone()
                for k, v in field.decoder.state_dict().items()
            }
        )
    observed, observed_shape = pack_observed(g.observed)
    return {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "storage": "blocks",
        "field_config": dataclasses.asdict(field.config),
        "construct_lo": field.construct_bounds[0],
        "construct_hi": field.construct_bounds[1],
        "origin": [float(v) for v in g.origin.cpu()],
        "grid_shape": list(g.shape),
        "state_dict": state,
        "observed": observed,
        "observed_shape": observed_shape,
        "scene": json.loads(json.dumps(nerf_map.scene)),
        "metadata": json.loads(json.dumps(nerf_map.metadata, default=str)),
    }


def _load_blocks(payload, path):
    """The BlockSdfField of a block checkpoint (`_block_payload`), validated."""
    names = {f.name for f in dataclasses.fields(FieldConfig)}
    config = FieldConfig(**{k: v for k, v in payload["field_config"].items() if k in names})
    state = payload["state_dict"]
    grid = BlockGrid(payload["origin"], config.voxel_size, payload["grid_shape"], config.truncation)
    slot, block_state = state["slot"].to(torch.int64), state["state"]
    sdf = state["sdf"]
    if tuple(slot.shape) != tuple(grid.slot.shape) or slot.shape != block_state.shape:
        raise MapCheckpointError(
            f"map checkpoint {path}: block table shape "
            f"{tuple(slot.shape)} does not match the grid's "
            f"{tuple(grid.slot.shape)}"
        )
    n = sdf.shape[0]
    used = slot[slot >= 0]
    if (
        sdf.dim() != 4
        or tuple(sdf.shape[1:]) != (BLOCK,) * 3
        or int(slot.max()) >= n
        or len(used) != n
        or len(torch.unique(used)) != n
    ):
        raise MapCheckpointError(
            f"map checkpoint {path}: its block table and pool of {n} blocks do not agree"
        )
    observed = unpack_observed(payload["observed"], payload["observed_shape"])
    if tuple(observed.shape) != tuple(sdf.shape):
        raise MapCheckpointError(
            f"map checkpoint {path}: observed bits {tuple(observed.shape)} do not match the pool"
        )
    grid.slot, grid.state = slot, block_state.to(torch.uint8)
    grid.block_weight = state["block_weight"].float()
    grid.sdf, grid.observed = sdf.float().contiguous(), observed
    grid.drop_weights()  # Made from the observed bits if fusion ever continues.
    color = "color_grid" in state
    field = BlockSdfField(grid, config, color=color)
    if color:
        if tuple(state["color_grid"].shape) != tuple(field.color_grid.shape):
            raise MapCheckpointError(
                f"map checkpoint {path}: colour pool "
                f"{tuple(state['color_grid'].shape)} does not match "
                f"the block pool's {tuple(field.color_grid.shape)}"
            )
        field.color_grid.data.copy_(state["color_grid"])
        field.decoder.load_state_dict(
            {k[len("decoder.") :]: v for k, v in state.items() if k.startswith("decoder.")}
        )
    field.construct_bounds = (payload["construct_lo"], payload["construct_hi"])
    return field


def save_map(nerf_map, path):
    """Writes `nerf_map` to `path` (atomically: a crash never leaves half a checkpoint)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    field = nerf_map.field
    if isinstance(field, BlockSdfField):
        payload = _block_payload(nerf_map)
        payload["checksum"] = _checksum(payload)
        return _write(payload, path)
    state = {k: v.detach().cpu().clone() for k, v in field.state_dict().items()}
    payload = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "field_config": dataclasses.asdict(field.config),
        # The constructor's bounds (before padding) rebuild the exact same grid.
        "construct_lo": field.construct_bounds[0],
        "construct_hi": field.construct_bounds[1],
        "grid_shape": list(field.grid_shape),
        "state_dict": state,
        # JSON round trip: only plain types, so `weights_only` loading accepts the file.
        "scene": json.loads(json.dumps(nerf_map.scene)),
        "metadata": json.loads(json.dumps(nerf_map.metadata, default=str)),
    }
    if nerf_map.observed is not None:
        payload["observed"], payload["observed_shape"] = pack_observed(nerf_map.observed)
    payload["checksum"] = _checksum(payload)
    return _write(payload, path)


def _write(payload, path):
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    tmp = path.with_name(path.name + ".tmp")
    # gzip around torch's (uncompressed) zip: the SDF sits at +-truncation over most of the
    # grid, so the file shrinks ~3x (44 -> 14 MB for multiroom); loading reads either form.
    try:
        tmp.write_bytes(gzip.compress(buffer.getvalue(), compresslevel=6, mtime=0))
        tmp.replace(path)
    except OSError:
        tmp.unlink(missing_ok=True)  # A full disk: no half file left taking the space.
        raise
    return path


def read_payload(path):
    """The raw dict a checkpoint holds (compressed or not), unvalidated: for tools and tests
    that inspect or edit a file; `load_map` is the way to use one."""
    data = Path(path).read_bytes()
    if data[:2] == GZIP_MAGIC:
        data = gzip.decompress(data)
    return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)


def _read(path):
    path = Path(path)
    if not path.is_file():
        raise MapCheckpointError(f"map checkpoint not found: {path}")
    if path.stat().st_size == 0:
        raise MapCheckpointError(
            f"map checkpoint {path} is empty (corrupt); rebuild it with "
            "`python -m diagrams.build_room1_map`"
        )
    try:
        payload = read_payload(path)  # Compressed (saved since 2026-12-22) or plain torch.
    except Exception as e:  # torch and gzip raise several types for damaged data.
        raise MapCheckpointError(
            f"map checkpoint {path} is corrupt or not a map file ({type(e).__name__}: {e}); "
            "rebuild it with `python -m diagrams.build_room1_map`"
        ) from e
    if not isinstance(payload, dict) or payload.get("format") != FORMAT_NAME:
        raise MapCheckpointError(f"{path} is not a nerfcbf_drake map checkpoint")
    version = payload.get("version")
    if version != FORMAT_VERSION:
        raise MapCheckpointError(
            f"map checkpoint {path} has format version {version}, this code reads version "
            f"{FORMAT_VERSION}; rebuild it with `python -m diagrams.build_room1_map`"
        )
    try:  # Before anything reads the entries (a tampered config could ask for a huge grid).
        intact = _checksum(payload) == payload["checksum"]
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise MapCheckpointError(
            f"map checkpoint {path} is incomplete or malformed ({type(e).__name__}: {e})"
        ) from e
    if not intact:
        raise MapCheckpointError(
            f"map checkpoint {path} is corrupt or was edited (checksum mismatch over its "
            "tensors, config and metadata); rebuild it"
        )
    return payload


def _bounds_overlap(have, want):
    """Whether two axis-aligned boxes share a volume (touching faces do not count)."""
    try:
        lo = np.maximum(np.asarray(have["bounds_lo"], float), np.asarray(want["bounds_lo"], float))
        hi = np.minimum(np.asarray(have["bounds_hi"], float), np.asarray(want["bounds_hi"], float))
    except (KeyError, TypeError, ValueError):
        return False
    return lo.shape == (3,) and bool(np.all(hi > lo))


def _check_scene(payload, scene, path):
    """A map built for another version of the scene (another file hash or bounds) is used with a
    WARNING naming both: the world changes after mapping (a box put down), and the staleness
    monitor and the live observation deal with it. Only a map whose bounds do not overlap the
    scene's (another room) is refused."""
    if scene is None:
        return
    want = scene_info(scene)
    have = payload.get("scene", {})
    same_hash = bool(have.get("sha256")) and have.get("sha256") == want["sha256"]
    lo_ok = np.allclose(have.get("bounds_lo", [np.nan] * 3), want["bounds_lo"], atol=1e-3)
    hi_ok = np.allclose(have.get("bounds_hi", [np.nan] * 3), want["bounds_hi"], atol=1e-3)
    if same_hash or (not have.get("sha256") and lo_ok and hi_ok):
        return
    if not _bounds_overlap(have, want):
        raise MapCheckpointError(
            f"map checkpoint {path} was built for scene '{have.get('name')}' (bounds "
            f"{have.get('bounds_lo')}..{have.get('bounds_hi')}), which does not overlap scene "
            f"'{want['name']}' ({want['file']}, bounds {want['bounds_lo']}..{want['bounds_hi']}); "
            "build a map for this scene with `python -m diagrams.build_room1_map --scene PATH`"
        )
    LOGGER.warning(
        "map checkpoint %s was built for scene '%s' (%s, sha256 %s), not for the loaded scene "
        "'%s' (%s, sha256 %s): using it as a map of an earlier version of this scene; where "
        "the world changed the map is stale",
        path,
        have.get("name"),
        have.get("file"),
        (have.get("sha256") or "none")[:12],
        want["name"],
        want["file"],
        (want["sha256"] or "none")[:12],
    )


def load_map(path, scene=None, device="cpu"):
    """Loads and validates a map checkpoint.

    Args:
        path: checkpoint file.
        scene: if given, the map should have been built for this scene (content hash); one
            built for another version of it loads with a warning, one whose bounds do not
            overlap the scene's is refused.
        device: torch device for the loaded field.

    Returns:
        NerfMap.

    Raises:
        MapCheckpointError: unreadable, wrong format/version, corrupt tensors, another scene
        (bounds do not overlap).
    """
    payload = _read(path)
    _check_scene(payload, scene, path)
    if payload.get("storage", "dense") == "blocks":
        if torch.device(device).type != "cpu":
            raise MapCheckpointError(
                f"map checkpoint {path} is on sparse blocks, which load "
                f"on the CPU only (device {device!r})"
            )
        try:
            field = _load_blocks(payload, path)
        except MapCheckpointError:
            raise
        except (KeyError, TypeError, ValueError, RuntimeError) as e:
            raise MapCheckpointError(
                f"map checkpoint {path} is incomplete or malformed: {e}"
            ) from e
        return NerfMap(field, scene=payload.get("scene"), metadata=payload.get("metadata"))
    try:
        names = {f.name for f in dataclasses.fields(FieldConfig)}
        config = FieldConfig(**{k: v for k, v in payload["field_config"].items() if k in names})
        field = SdfGridField(payload["construct_lo"], payload["construct_hi"], config)
        state = payload["state_dict"]
        if list(field.grid_shape) != list(payload["grid_shape"]):
            raise MapCheckpointError(f"map checkpoint {path}: grid shape does not match config")
        field.load_state_dict(state)
        observed = None
        if "observed" in payload:
            observed = unpack_observed(payload["observed"], payload["observed_shape"])
            if tuple(observed.shape) != tuple(field.sdf.shape[2:]):
                raise MapCheckpointError(
                    f"map checkpoint {path}: observed grid shape "
                    f"{tuple(observed.shape)} does not match the SDF grid"
                )
    except MapCheckpointError:
        raise
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise MapCheckpointError(f"map checkpoint {path} is incomplete or malformed: {e}") from e
    field.to(device)
    return NerfMap(
        field,
        scene=payload.get("scene"),
        metadata=payload.get("metadata"),
        observed=None if observed is None else observed.to(device),
    )


def read_metadata(path):
    """(scene, metadata) dicts of a checkpoint, validated for format and version."""
    payload = _read(path)
    return payload.get("scene", {}), payload.get("metadata", {})
