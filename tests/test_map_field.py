"""The map's one field interface (nerfcbf_drake/nerf/map_field.py): both storages implement
all of it, with the same signatures, and the library asks no field which storage it is."""

import inspect
import re
from pathlib import Path

import pytest

from nerfcbf_drake.nerf.block_field import BlockSdfField
from nerfcbf_drake.nerf.field import SdfGridField
from nerfcbf_drake.nerf.map_field import MapField

STORAGES = (SdfGridField, BlockSdfField)
PACKAGE = Path(__file__).resolve().parent.parent / "nerfcbf_drake"


def _interface():
    """MapField's methods and properties by name (what every storage must offer)."""
    return {
        name: member
        for name, member in vars(MapField).items()
        if not name.startswith("_")
        and (callable(member) or isinstance(member, (property, classmethod)))
    }


@pytest.mark.parametrize("storage", STORAGES, ids=lambda c: c.__name__)
def test_every_storage_implements_every_method_of_the_interface(storage):
    interface = _interface()
    assert {"render_snapshot", "grower", "from_checkpoint", "checkpoint_state"} <= set(interface)
    for name, member in interface.items():
        assert hasattr(storage, name), f"{storage.__name__} lacks MapField.{name}"
        if isinstance(member, property):
            continue
        want = inspect.signature(getattr(MapField, name)).parameters
        got = inspect.signature(getattr(storage, name)).parameters
        # The interface's parameters, in order; more only where they have defaults.
        assert list(got)[: len(want)] == list(want), f"{storage.__name__}.{name}{list(got)}"
        extra = list(got.values())[len(want) :]
        assert all(p.default is not p.empty for p in extra), f"{storage.__name__}.{name}"
    assert storage.storage in ("dense", "blocks")
    assert len({s.storage for s in STORAGES}) == len(STORAGES)


def test_no_module_but_the_storages_asks_which_storage_a_field_is():
    """`isinstance(..., BlockSdfField)`, `on_blocks` and `storage ==` branches live only in
    the two storage modules."""
    pattern = re.compile(
        r"isinstance\(.*BlockSdfField|isinstance\(.*SdfGridField|on_blocks|storage =="
    )
    storages = {PACKAGE / "nerf" / "field.py", PACKAGE / "nerf" / "block_field.py"}
    found = [
        f"{path.relative_to(PACKAGE)}:{n}: {line.strip()}"
        for path in PACKAGE.rglob("*.py")
        if path not in storages
        for n, line in enumerate(path.read_text().splitlines(), 1)
        if pattern.search(line)
    ]
    assert found == []
