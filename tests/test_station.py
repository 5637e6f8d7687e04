"""The room station alone: its exported ports (names, sizes, types) and what they carry."""

import numpy as np
import pytest
from pydrake.geometry import QueryObject
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator
from pydrake.systems.sensors import ImageDepth32F, ImageRgba8U

from nerfcbf_drake.robots.plants import PlanarRobotPlant
from nerfcbf_drake.scenes.scene import load_scene
from nerfcbf_drake.sensing.camera import PinholeCameraConfig
from nerfcbf_drake.sim.station import (
    CBF_CAMERA,
    DISPLAY_CAMERA,
    MakeRoomStation,
    station_camera,
    station_plant,
    station_scene_graph,
)

# Box room: x in [-3, 3], y in [-2, 2], z in [0, 2.5] (conftest.write_box_room).
START = [0.5, 0.0, 1.0, 0.0]  # 2.5 m from the +x wall, facing it.


def _port_names(system, kind):
    count = system.num_input_ports() if kind == "input" else system.num_output_ports()
    get = system.get_input_port if kind == "input" else system.get_output_port
    return [get(i).get_name() for i in range(count)]


@pytest.mark.parametrize("dynamics, n, m", [("single", 4, 3), ("double", 6, 3), ("dubins", 4, 2)])
def test_default_station_ports(box_room, dynamics, n, m):
    station = MakeRoomStation(load_scene(box_room), dynamics)
    assert station.get_name() == "room_station"
    assert _port_names(station, "input") == ["command"]
    assert _port_names(station, "output") == [
        "state",
        "full_state",
        "tracking_error",
        "body_pose",
        "query_object",
        f"{CBF_CAMERA}.depth_image",
        f"{CBF_CAMERA}.color_image",
        f"{DISPLAY_CAMERA}.depth_image",
        f"{DISPLAY_CAMERA}.color_image",
    ]
    assert station.GetInputPort("command").size() == m
    assert station.GetOutputPort("state").size() == n
    plant = station_plant(station)
    assert isinstance(plant, PlanarRobotPlant) and plant.model.name == dynamics
    assert station_scene_graph(station).get_name() == "scene_graph"


def test_station_ports_carry_the_room_seen_from_the_robot(box_room):
    small = PinholeCameraConfig(width=32, height=20, fx=16.0, fy=16.0, cx=15.95, cy=9.95)
    wide = PinholeCameraConfig(width=64, height=40, fx=32.0, fy=32.0, cx=31.95, cy=19.95)
    station = MakeRoomStation(
        load_scene(box_room), "single", cameras={"a": small, "b": wide}, initial_state=START
    )
    assert _port_names(station, "output")[5:] == [
        "a.depth_image",
        "a.color_image",
        "b.depth_image",
        "b.color_image",
    ]
    context = station.CreateDefaultContext()
    station.GetInputPort("command").FixValue(context, [1.0, 0.0, 0.0])

    np.testing.assert_allclose(station.GetOutputPort("state").Eval(context), START)
    X_WB = station.GetOutputPort("body_pose").Eval(context)
    assert isinstance(X_WB, RigidTransform)
    np.testing.assert_allclose(X_WB.translation(), START[:3])
    assert isinstance(station.GetOutputPort("query_object").Eval(context), QueryObject)
    for name, config in (("a", small), ("b", wide)):
        depth = station.GetOutputPort(f"{name}.depth_image").Eval(context)
        color = station.GetOutputPort(f"{name}.color_image").Eval(context)
        assert isinstance(depth, ImageDepth32F) and isinstance(color, ImageRgba8U)
        assert (depth.width(), depth.height()) == (config.width, config.height)
        assert (color.width(), color.height()) == (config.width, config.height)
        # The centre pixel looks straight at the +x wall, 2.5 m ahead (z-depth).
        centre = np.asarray(depth.data)[config.height // 2, config.width // 2, 0]
        assert centre == pytest.approx(2.5, abs=0.01)
    assert (
        station_camera(station, "a")
        .depth_image_32F_output_port()
        .Eval(station_camera(station, "a").GetMyContextFromRoot(context))
        .width()
        == small.width
    )

    # One control tick at 1 m/s forward: the exported state and the camera follow the command.
    simulator = Simulator(station, context)
    simulator.AdvanceTo(0.1 + 1e-6)
    state = station.GetOutputPort("state").Eval(simulator.get_context())
    np.testing.assert_allclose(state, [0.6, 0.0, 1.0, 0.0], atol=1e-9)
    depth = station.GetOutputPort("a.depth_image").Eval(simulator.get_context())
    assert np.asarray(depth.data)[small.height // 2, small.width // 2, 0] == pytest.approx(
        2.4, abs=0.01
    )


def test_stations_sharing_one_render_engine_see_what_a_fresh_station_sees(box_room):
    """`drake_render.make_scene_render_engine`: stations (and SceneRenderers) that clone one
    engine holding the room render the same depth and colour images, bit for bit, as ones
    that register the room themselves, in a textured scene (Room1) and a plain one; and a
    clone rendered in one station leaves the others unchanged."""
    from nerfcbf_drake.scenes.scene import default_start_pose
    from nerfcbf_drake.sensing.camera import cbf_camera_config, planar_poses_to_X_WC
    from nerfcbf_drake.sensing.drake_render import SceneRenderer, make_scene_render_engine

    cam = PinholeCameraConfig(width=48, height=40, fx=24.0, fy=24.0, cx=23.95, cy=19.95)
    for path in (None, box_room):
        scene = load_scene(path)
        engine = make_scene_render_engine(scene)
        start = np.asarray(default_start_pose(scene))
        poses = [
            start + [dx, dy, 0.0, yaw]
            for dx, dy, yaw in (
                (0.0, 0.0, 0.0),
                (0.3, -0.2, 1.0),
                (-0.4, 0.3, 2.5),
                (0.1, 0.4, -2.0),
            )
        ]

        def images(render_engine):
            station = MakeRoomStation(
                scene,
                "double",
                cameras={"a": cam},
                initial_state=list(poses[0]) + [0.0, 0.0],
                render_engine=render_engine,
            )
            out = []
            for pose in poses:
                context = station.CreateDefaultContext()
                station_plant(station).set_state(
                    station_plant(station).GetMyMutableContextFromRoot(context),
                    np.r_[pose, 0.0, 0.0],
                )
                out.append(
                    (
                        np.asarray(
                            station.GetOutputPort("a.depth_image").Eval(context).data
                        ).copy(),
                        np.asarray(
                            station.GetOutputPort("a.color_image").Eval(context).data
                        ).copy(),
                    )
                )
            return out

        fresh = images(None)
        assert all(np.isfinite(d).mean() > 0.5 and c[..., :3].std() > 0 for d, c in fresh)
        assert not np.array_equal(fresh[0][0], fresh[1][0])  # The poses see different views.
        for _ in range(2):  # Two stations cloned from one engine, one after the other.
            for (d0, c0), (d1, c1) in zip(fresh, images(engine)):
                np.testing.assert_array_equal(d1, d0)
                np.testing.assert_array_equal(c1, c0)
        X = planar_poses_to_X_WC(poses)
        cbf = cbf_camera_config()
        np.testing.assert_array_equal(
            SceneRenderer(scene, cbf, engine).render_depth(X),
            SceneRenderer(scene, cbf).render_depth(X),
        )
        np.testing.assert_array_equal(
            SceneRenderer(scene, cam, engine).render_color(X),
            SceneRenderer(scene, cam).render_color(X),
        )
