"""Versioned map checkpoints: save, load, validate.

A checkpoint is a gzip-compressed `torch.save` file (an uncompressed one, as written before
2026-12-22, loads too) holding only plain containers and tensors (so it loads with
`weights_only=True`, no pickled code):

    format: "nerfcbf_drake.nerf_map", version: FORMAT_VERSION,
    storage: the field's storage ("dense", or absent in files written before the tag;
        "blocks"), and what that storage writes (`MapField.checkpoint_state`):
    field_config: dict (FieldConfig), origin / grid shapes,
    state_dict: the field's tensors,
    observed (optional): the observed grid, bit-packed uint8, and observed_shape
        (`nerf.observed`; a map saved without one renders as if all space were observed),
    checksum: SHA-256 over every other entry: the tensors' bytes and the canonical JSON of
        the rest (so a flipped byte or an edited `beta` in the field config is refused),
    scene: {name, file, sha256, bounds_lo, bounds_hi},
    metadata: {training time, held-out depth L1, scan size, ...}.

A map on sparse blocks (a block build, `block_field.BlockSdfField`) is saved with its block
grid's origin and shape, and as tensors the block table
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

import gzip
import hashlib
import io
import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional, Union

import numpy as np
import torch

from nerfcbf_drake.errors import UserError
from nerfcbf_drake.nerf.block_field import BlockSdfField
from nerfcbf_drake.nerf.field import SdfGridField
from nerfcbf_drake.nerf.map import NerfMap, scene_info
from nerfcbf_drake.nerf.map_field import CheckpointMismatch

if TYPE_CHECKING:  # Annotations only.
    from nerfcbf_drake.scenes.scene import Scene

LOGGER = logging.getLogger(__name__)
FORMAT_NAME = "nerfcbf_drake.nerf_map"
FORMAT_VERSION = 2  # 2: the checksum covers the config and metadata too, not only tensors.
GZIP_MAGIC = b"\x1f\x8b"


class MapCheckpointError(UserError, RuntimeError):
    """A map checkpoint cannot be used (corrupt, wrong version, or for another scene)."""


def _checksum(payload: dict[str, Any]) -> str:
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


# The field type of each storage tag a checkpoint holds (`MapField.storage`); a file without
# one is dense (written before the tag existed).
FIELD_TYPES = {cls.storage: cls for cls in (SdfGridField, BlockSdfField)}


def save_map(nerf_map: NerfMap, path: Union[str, Path]) -> Path:
    """Writes `nerf_map` to `path` (atomically: a crash never leaves half a checkpoint)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        **nerf_map.field.checkpoint_state(nerf_map.observed),
        # JSON round trip: only plain types, so `weights_only` loading accepts the file.
        "scene": json.loads(json.dumps(nerf_map.scene)),
        "metadata": json.loads(json.dumps(nerf_map.metadata, default=str)),
    }
    payload["checksum"] = _checksum(payload)
    return _write(payload, path)


def _write(payload: dict[str, Any], path: Path) -> Path:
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


def read_payload(path: Union[str, Path]) -> dict[str, Any]:
    """The raw dict a checkpoint holds (compressed or not), unvalidated: for tools and tests
    that inspect or edit a file; `load_map` is the way to use one."""
    data = Path(path).read_bytes()
    if data[:2] == GZIP_MAGIC:
        data = gzip.decompress(data)
    return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)


def _read(path: Union[str, Path]) -> dict[str, Any]:
    path = Path(path)
    if path.is_dir():
        raise MapCheckpointError(f"map checkpoint {path} is a directory, not a checkpoint file")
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


def _bounds_overlap(have: dict[str, Any], want: dict[str, Any]) -> bool:
    """Whether two axis-aligned boxes share a volume (touching faces do not count)."""
    try:
        lo = np.maximum(np.asarray(have["bounds_lo"], float), np.asarray(want["bounds_lo"], float))
        hi = np.minimum(np.asarray(have["bounds_hi"], float), np.asarray(want["bounds_hi"], float))
    except (KeyError, TypeError, ValueError):
        return False
    return lo.shape == (3,) and bool(np.all(hi > lo))


def _check_scene(payload: dict[str, Any], scene: Optional["Scene"], path: Union[str, Path]) -> None:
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


def load_map(
    path: Union[str, Path], scene: Optional["Scene"] = None, device: str = "cpu"
) -> NerfMap:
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
    storage = payload.get("storage", "dense")
    if storage not in FIELD_TYPES:
        raise MapCheckpointError(
            f"map checkpoint {path} holds storage {storage!r}, this code reads "
            f"{', '.join(FIELD_TYPES)}"
        )
    try:
        field, observed = FIELD_TYPES[storage].from_checkpoint(payload, device)
    except CheckpointMismatch as e:
        raise MapCheckpointError(f"map checkpoint {path}: {e}") from e
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise MapCheckpointError(f"map checkpoint {path} is incomplete or malformed: {e}") from e
    return NerfMap(
        field, scene=payload.get("scene"), metadata=payload.get("metadata"), observed=observed
    )


def read_metadata(path: Union[str, Path]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(scene, metadata) dicts of a checkpoint, validated for format and version."""
    payload = _read(path)
    return payload.get("scene", {}), payload.get("metadata", {})
