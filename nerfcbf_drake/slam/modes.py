"""The online mapping modes of NeRF SLAM (`TeleopConfig.mapping`; help texts in the registry).

A module of its own, importing nothing, so the configuration can name the modes without
loading the SLAM system (torch).
"""

import typing
from typing import Literal

MappingMode = Literal["thread", "inline", "off"]
MAPPING_MODES: tuple[str, ...] = typing.get_args(MappingMode)
