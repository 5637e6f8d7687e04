"""Shared test fixtures: analytic scenes and predictors that need no rendering."""

import os

import numpy as np
import pytest
from box_rooms import write_box_room_obj

from nerfcbf_drake.safety.predictors import ObservationPredictor
from nerfcbf_drake.sensing.camera import cbf_camera_config


class WallPredictor(ObservationPredictor):
    """Exact z-depth of the infinite plane x = wall_x seen from camera poses (analytic)."""

    def __init__(self, wall_x, camera_config=None):
        self.wall_x = wall_x
        self.camera_config = camera_config or cbf_camera_config()
        self.calls = 0
        self.images = 0

    def predict_depth(self, X_WC):
        X_WC = np.asarray(X_WC)
        self.calls += 1
        self.images += len(X_WC)
        rays = self.camera_config.pixel_rays()  # (h, w, 3), unit z in C.
        out = np.empty((len(X_WC),) + self.camera_config.shape, np.float32)
        for i, X in enumerate(X_WC):
            d_world_x = np.einsum("j,hwj->hw", X[0, :3], rays)
            t = (self.wall_x - X[0, 3]) / np.where(np.abs(d_world_x) < 1e-12, 1e-12, d_world_x)
            depth = np.where(t > 0, t, np.inf)
            depth = np.where(depth > self.camera_config.depth_max, np.inf, depth)
            depth = np.where(depth < self.camera_config.depth_min, 0.0, depth)
            out[i] = depth
        return out


class ConstantDepthPredictor(ObservationPredictor):
    """Predicts the same depth everywhere, whatever the pose."""

    def __init__(self, value, camera_config=None):
        self.value = value
        self.camera_config = camera_config or cbf_camera_config()

    def predict_depth(self, X_WC):
        return np.full((len(X_WC),) + self.camera_config.shape, self.value, np.float32)


@pytest.fixture
def camera():
    return cbf_camera_config()


def write_box_room(path, lo=(-3.0, -2.0, 0.0), hi=(3.0, 2.0, 2.5)):
    """Writes an empty closed box room as `path` (an OBJ, inward normals, CCW seen from
    inside; one colour per face in a .mtl beside it)."""
    return write_box_room_obj(path.parent, lo, hi, boxes=[], name=path.stem)


@pytest.fixture
def box_room(tmp_path):
    return write_box_room(tmp_path / "box_room.obj")


def kernel_or_skip(skip=True):
    """Whether the compiled render kernel is available. Without it a test that needs it skips
    (skip=False: returns False), except under NERFCBF_REQUIRE_KERNEL=1 (CI, where installing
    the package builds it), where a missing kernel fails the test."""
    from nerfcbf_drake.nerf import kernel

    if kernel.available():
        return True
    reason = f"C render kernel unavailable: {kernel.unavailable_reason()}"
    if os.environ.get("NERFCBF_REQUIRE_KERNEL") == "1":
        pytest.fail(f"{reason} (NERFCBF_REQUIRE_KERNEL=1)")
    if skip:
        pytest.skip(reason)
    return False
