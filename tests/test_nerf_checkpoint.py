"""Checkpoint round trip and validation errors."""

import numpy as np
import pytest
import torch
from box_rooms import small_box_map, small_box_scene, write_box_room_obj

from nerfcbf_drake.nerf.checkpoint import (
    FORMAT_VERSION,
    MapCheckpointError,
    load_map,
    read_metadata,
    read_payload,
    save_map,
)
from nerfcbf_drake.scenes.scene import load_scene
from nerfcbf_drake.sensing.camera import cbf_camera_config, planar_poses_to_X_WC


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "box_map.pt"
    save_map(small_box_map(), path)
    return path


def test_round_trip_preserves_field_metadata_and_renders(saved):
    original = small_box_map()
    loaded = load_map(saved, scene=small_box_scene())
    assert torch.equal(loaded.field.sdf, original.field.sdf)
    assert torch.equal(loaded.field.color_grid, original.field.color_grid)
    assert loaded.scene["sha256"] == original.scene["sha256"]
    assert loaded.metadata["heldout_depth_l1_m"] == pytest.approx(
        original.metadata["heldout_depth_l1_m"]
    )
    X = planar_poses_to_X_WC([[-0.5, 0.2, 1.0, 0.3]])
    cam = cbf_camera_config()
    np.testing.assert_array_equal(loaded.render_depth(X, cam), original.render_depth(X, cam))
    scene, meta = read_metadata(saved)
    assert scene["name"] == "box_room" and "time_total_s" in meta


def test_missing_file(tmp_path):
    with pytest.raises(MapCheckpointError, match="not found"):
        load_map(tmp_path / "nope.pt")


@pytest.mark.parametrize("damage", ["truncate", "garbage"])
def test_corrupt_file_is_reported(saved, tmp_path, damage):
    data = saved.read_bytes()
    bad = tmp_path / "bad.pt"
    bad.write_bytes(data[: len(data) // 2] if damage == "truncate" else b"\x00junk" * 100)
    with pytest.raises(MapCheckpointError, match="corrupt"):
        load_map(bad)


def test_tampered_tensor_fails_checksum(saved, tmp_path):
    payload = read_payload(saved)
    payload["state_dict"]["sdf"][0, 0, 3, 3, 3] += 0.01
    bad = tmp_path / "tampered.pt"
    torch.save(payload, bad)
    with pytest.raises(MapCheckpointError, match="checksum"):
        load_map(bad)


@pytest.mark.parametrize(
    "entry, edit",
    [
        ("field_config", lambda c: c.update(beta=2.0 * c["beta"])),  # Moves predicted depths.
        ("metadata", lambda m: m.update(heldout_depth_l1_m=0.0)),
        ("scene", lambda s: s.update(name="renamed")),
        ("construct_lo", lambda lo: lo.__setitem__(0, lo[0] - 0.04)),
    ],
)
def test_tampered_config_or_metadata_fails_checksum(saved, tmp_path, entry, edit):
    payload = read_payload(saved)
    edit(payload[entry])
    bad = tmp_path / "tampered.pt"
    torch.save(payload, bad)
    with pytest.raises(MapCheckpointError, match="checksum"):
        load_map(bad)
    with pytest.raises(MapCheckpointError, match="checksum"):
        read_metadata(bad)


def test_empty_file_and_flipped_byte_are_reported(saved, tmp_path):
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    with pytest.raises(MapCheckpointError, match="corrupt"):
        load_map(empty)
    data = bytearray(saved.read_bytes())
    data[len(data) // 2] ^= 0x01  # Inside the tensor data, the bulk of the file.
    flipped = tmp_path / "flipped.pt"
    flipped.write_bytes(bytes(data))
    with pytest.raises(MapCheckpointError, match="corrupt"):
        load_map(flipped)


def test_checkpoint_errors_are_user_errors():
    from nerfcbf_drake.errors import UserError

    assert issubclass(MapCheckpointError, UserError) and issubclass(
        MapCheckpointError, RuntimeError
    )


def test_wrong_version_is_reported(saved, tmp_path):
    payload = read_payload(saved)
    payload["version"] = FORMAT_VERSION + 1
    bad = tmp_path / "future.pt"
    torch.save(payload, bad)
    with pytest.raises(MapCheckpointError, match="version"):
        load_map(bad)


def test_not_a_map_file(tmp_path):
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(MapCheckpointError, match="not a nerfcbf_drake map"):
        load_map(other)


def test_earlier_version_of_the_scene_loads_with_a_warning(saved, tmp_path, caplog):
    """Another file (hash and bounds changed: the room grew), bounds overlapping: a warning
    naming both scenes, and the map is the saved one."""
    other = load_scene(write_box_room_obj(tmp_path, room_hi=(2.2, 1.5, 2.5), name="wider"))
    with caplog.at_level("WARNING", logger="nerfcbf_drake.nerf.checkpoint"):
        loaded = load_map(saved, scene=other)
    assert loaded.scene["name"] == "box_room"
    warning = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warning) == 1
    assert "'box_room'" in warning[0] and "'wider'" in warning[0]


def test_same_scene_loads_without_a_warning(saved, caplog):
    with caplog.at_level("WARNING", logger="nerfcbf_drake.nerf.checkpoint"):
        load_map(saved, scene=small_box_scene())
    assert not [r for r in caplog.records if r.levelname == "WARNING"]


def test_scene_with_disjoint_bounds_is_rejected(saved, tmp_path):
    far = load_scene(
        write_box_room_obj(
            tmp_path, room_lo=(10.0, 10.0, 0.0), room_hi=(12.0, 12.0, 2.5), boxes=[], name="far"
        )
    )
    with pytest.raises(MapCheckpointError, match="does not overlap scene 'far'"):
        load_map(saved, scene=far)


def test_saved_maps_are_compressed_and_plain_files_still_load(saved, tmp_path):
    """save_map writes gzip (the SDF's saturated band compresses); a checkpoint written as a
    plain torch file (before 2026-12-22: the shipped Room1 map) loads the same."""
    data = saved.read_bytes()
    assert data[:2] == b"\x1f\x8b"
    plain = tmp_path / "plain.pt"
    torch.save(read_payload(saved), plain)
    assert plain.read_bytes()[:2] == b"PK" and plain.stat().st_size > 2 * len(data)
    a, b = load_map(saved), load_map(plain)
    for name, tensor in a.field.state_dict().items():
        assert torch.equal(tensor, b.field.state_dict()[name])
    assert torch.equal(a.observed, b.observed)


def test_the_storage_tag_picks_the_field_and_a_file_without_one_is_dense(saved, tmp_path):
    """A checkpoint names its field's storage (`MapField.storage`); a dense file written
    before the tag existed (the shipped maps) loads as dense; an unknown one is refused."""
    from nerfcbf_drake.nerf.checkpoint import _checksum
    from nerfcbf_drake.nerf.field import SdfGridField

    payload = read_payload(saved)
    assert payload["storage"] == "dense"
    original = load_map(saved)
    for name, storage in (("untagged.pt", None), ("hashed.pt", "hashed")):
        edited = dict(payload)
        edited.pop("storage")
        if storage is not None:
            edited["storage"] = storage
        edited["checksum"] = _checksum(edited)
        torch.save(edited, tmp_path / name)
    untagged = load_map(tmp_path / "untagged.pt")
    assert isinstance(untagged.field, SdfGridField)
    assert torch.equal(untagged.field.sdf, original.field.sdf)
    assert torch.equal(untagged.observed, original.observed)
    with pytest.raises(MapCheckpointError, match="storage 'hashed', this code reads dense, blocks"):
        load_map(tmp_path / "hashed.pt")
