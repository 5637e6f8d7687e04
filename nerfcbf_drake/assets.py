"""Where the shipped assets are: the top-level `models/` directory, installed as the package
data `nerfcbf_drake.models` (pyproject.toml maps one onto the other).

Found through `importlib.resources`, so a non-editable install (site-packages, no checkout)
finds the shipped scenes (Room1 and its map, `multiroom`, `corridor_poles`, `office`) as a
checkout does. A checkout run without any install
(the package found from the working directory) has no `nerfcbf_drake.models` to import; it
uses the `models/` directory beside the package.
"""

import importlib.resources
import os
from pathlib import Path
from typing import Optional

MODELS_PACKAGE = "nerfcbf_drake.models"


def models_dir() -> Path:
    """The directory of the shipped models (scenes and maps), as a file-system path."""
    try:
        root = importlib.resources.files(MODELS_PACKAGE)
    except ModuleNotFoundError:
        return Path(__file__).resolve().parent.parent / "models"
    # Drake and torch open files by name: the package must live on the file system (it does
    # for wheels and editable installs; a zipped install would not work).
    return Path(os.fspath(root))  # type: ignore[call-overload]  # A file-system Traversable is a PathLike.


SHIPPED_SCENES = ("room1", "multiroom", "corridor_poles", "office")  # models/<name>/.


def shipped_scene_dir(name: str) -> Optional[Path]:
    """The folder of a shipped scene named `name` (e.g. "multiroom"), or None if none is."""
    if name not in SHIPPED_SCENES:
        return None
    directory = models_dir() / name
    return directory if (directory / "scene.json").is_file() else None


def room1_dir() -> Path:
    """The shipped Room1 stand-in: room1.obj/.mtl, its texture atlas, scene.json, the map."""
    return models_dir() / "room1"


def room1_map_path() -> Path:
    """The pretrained NeRF map shipped with Room1."""
    return room1_dir() / "room1_map.pt"
