"""A robot's body pose in the world from its planar pose [x, y, z, yaw] (frames: `sensing.camera`).

The plants and the cameras both need it; it lives with the robots so that they import nothing
of sensing.
"""

from collections.abc import Sequence

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw


def planar_pose_to_X_WB(pose: Sequence[float] | np.ndarray) -> RigidTransform:
    """(x, y, z, yaw) -> X_WB."""
    x, y, z, yaw = (float(v) for v in pose[:4])
    # pydrake's stub types p as an ndarray only; any 3-vector is accepted.
    return RigidTransform(RollPitchYaw(0.0, 0.0, yaw), [x, y, z])  # type: ignore[call-overload]
