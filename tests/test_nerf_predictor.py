"""NerfPredictor: interface, shapes and conventions, accuracy against Drake's true depth."""

import numpy as np
import pytest
from box_rooms import small_box_map, small_box_scene

from nerfcbf_drake.nerf.predictor import NerfPredictor
from nerfcbf_drake.safety.predictors import GroundTruthPredictor, ObservationPredictor
from nerfcbf_drake.sensing.camera import cbf_camera_config, planar_poses_to_X_WC


def test_shapes_dtype_and_single_pose():
    predictor = NerfPredictor(small_box_map())
    assert isinstance(predictor, ObservationPredictor)
    X = planar_poses_to_X_WC(
        np.c_[np.linspace(-1, 0.5, 7), np.zeros(7), np.ones(7), np.linspace(-3, 3, 7)]
    )
    depth = predictor.predict_depth(X)
    assert depth.shape == (7, 68, 120) and depth.dtype == np.float32
    single = predictor.predict_depth(X[0])
    assert single.shape == (1, 68, 120)
    np.testing.assert_array_equal(single[0], depth[0])
    assert predictor.predict_depth(np.zeros((0, 4, 4))).shape == (0, 68, 120)
    with pytest.raises(ValueError):
        predictor.predict_depth(np.zeros((3, 3)))


def test_inf_where_nothing_is_hit():
    predictor = NerfPredictor(small_box_map())
    # Outside the room, looking away from it: the map holds nothing there.
    X = planar_poses_to_X_WC([[5.0, 0.0, 1.0, 0.0]])
    assert np.isinf(predictor.predict_depth(X)).all()


def test_matches_true_depth_on_the_box_room():
    scene = small_box_scene()
    cam = cbf_camera_config()
    X = planar_poses_to_X_WC(
        [
            [-0.7, -0.4, 1.0, 0.5],
            [0.3, 0.5, 1.2, -2.2],
            [-1.1, 0.8, 0.8, -0.9],
            [0.0, -0.9, 1.5, 1.6],
        ]
    )
    pred = NerfPredictor(small_box_map(), cam, margin=0.0).predict_depth(X)  # The raw map.
    true = GroundTruthPredictor(scene, cam).predict_depth(X)
    valid = np.isfinite(true) & (true > 0)
    filled = np.where(np.isfinite(pred), pred, cam.depth_max)
    assert np.abs(filled - true)[valid].mean() < 0.02  # meters, small test map
    for p, t in zip(pred, true):
        assert abs(p[np.isfinite(p)].min() - t[np.isfinite(t)].min()) < 0.03
