"""The Meshcat page in headless Chromium: the room is drawn and a teleop key moves the robot.

Runs Debian's /usr/bin/chromium through Playwright for Python (never `playwright install`).
Without Chromium or Playwright the tests skip, unless NERFCBF_REQUIRE_BROWSER=1 (CI), where
they fail. Set NERFCBF_SCREENSHOT_DIR to keep the screenshots.

  * `test_room_is_drawn_and_a_key_moves_the_robot`: the teleop diagram in this process (the
    test thread owns Meshcat and steps the simulator, so timing is deterministic); pixel
    checks on the screenshot; ArrowUp in the page, then the simulator advances and the robot
    must move, in the plant and in the page's scene tree.
  * `test_quadrotor_flown_up_and_down_stops_short_of_ceiling_and_floor`: R then F held in the
    page fly the quadrotor toward the box room's ceiling and floor; the logged true clearance of
    its collision spheres (and of its 100 Hz body path) stays positive, and the page shows the
    body where the simulation has it.
  * `test_cli_teleop_key_moves_the_robot`: `python -m diagrams.room1_teleop --policy teleop`
    as a user runs it (real time, until Ctrl-C); the test reads the printed URL, presses
    ArrowUp in the page, waits for the robot to move there, stops the run with SIGINT and
    checks the run's log.csv.
"""

import csv
import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from loopback import loopback_meshcat

pytestmark = pytest.mark.browser

REPO_ROOT = Path(__file__).resolve().parent.parent
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]
VIEWPORT = {"width": 1024, "height": 640}  # pixels.
BOX_START = [-1.5, 0.0, 1.0, 0.0]  # x, y, z, yaw in the test box room (4.5 m from a wall).
PAGE_TIMEOUT_MS = 20000  # milliseconds to wait for the page to connect and draw.
CLI_TIMEOUT_S = 60.0  # seconds the CLI run may take to start, and to stop after Ctrl-C.
FORWARD_BUTTON = "Forward (Up)"  # TeleopPolicy's button bound to ArrowUp.
MIN_MOVE_M = 0.2  # meters; one ArrowUp press drives 0.5 m/s for 0.6 s = 0.3 m.


def _fail_or_skip(reason):
    if os.environ.get("NERFCBF_REQUIRE_BROWSER") == "1":
        pytest.fail(f"{reason} (NERFCBF_REQUIRE_BROWSER=1)")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    """A persistent headless Chromium context with a fresh user-data dir."""
    if not os.path.exists(CHROMIUM):
        _fail_or_skip(f"{CHROMIUM} is missing (apt-get install chromium)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _fail_or_skip("Playwright for Python is not installed (pip install playwright)")
    with sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(tmp_path_factory.mktemp("chromium-profile")),
            executable_path=CHROMIUM,
            args=CHROMIUM_FLAGS,
            headless=True,
            viewport=VIEWPORT,
        )
        try:
            yield context
        finally:
            context.close()


def keep_screenshot(path):
    target = os.environ.get("NERFCBF_SCREENSHOT_DIR")
    if target:
        os.makedirs(target, exist_ok=True)
        shutil.copy(path, Path(target) / Path(path).name)


# JavaScript helpers. `viewer.scene_tree.find` creates missing nodes, so walk `children`.
JS_NODE = """(path) => {
    let node = viewer.scene_tree;
    for (const name of path) { node = node.children[name]; if (!node) return null; }
    return node;
}"""
JS_HAS_MESH = f"""(path) => {{
    const node = ({JS_NODE})(path);
    if (!node) return false;
    let meshes = 0;
    node.object.traverse((o) => {{ if (o.isMesh && o.geometry) meshes += 1; }});
    return meshes > 0;
}}"""
JS_POSITION = f"""(path) => {{
    const node = ({JS_NODE})(path);
    return node ? [node.object.position.x, node.object.position.y, node.object.position.z]
                : null;
}}"""
# Meshcat renders on demand: a texture that finishes loading after the last scene message
# stays undrawn until something marks the view dirty, so mark it before waiting two frames.
JS_TWO_FRAMES = (
    "() => new Promise(r => { viewer.set_dirty(); "
    "requestAnimationFrame(() => requestAnimationFrame(r)); })"
)
JS_CONNECTED = (
    "() => typeof viewer !== 'undefined' && viewer.connection !== undefined && "
    "viewer.connection.readyState === 1"
)


def open_meshcat(context, url, room_name, body="robot_body"):
    """Opens the page and waits until it is connected and the room and robot `body` (the
    frame's name under /drake/visualizer) are drawn."""
    page = context.new_page()
    page.goto(url)
    page.wait_for_function(JS_CONNECTED, timeout=PAGE_TIMEOUT_MS)
    for path in (
        ["drake", "visualizer", room_name],
        ["drake", "visualizer", body],
        ["drake", "safety_filter", "robot", "frustum"],
    ):
        page.wait_for_function(JS_HAS_MESH, arg=path, timeout=PAGE_TIMEOUT_MS)
    page.evaluate(JS_TWO_FRAMES)
    page.evaluate(JS_TWO_FRAMES)
    return page


def screenshot_rgb(page, path):
    from PIL import Image  # Pillow comes with matplotlib, a dependency.

    page.evaluate(JS_TWO_FRAMES)
    page.screenshot(path=str(path))
    return np.asarray(Image.open(path).convert("RGB"), dtype=np.int16)


def screenshot_with_hidden(page, meshcat, path, png):
    """A screenshot with the Meshcat subtree `path` hidden (shown again afterwards)."""
    names = [name for name in path.split("/") if name]
    meshcat.SetProperty(path, "visible", False)
    page.wait_for_function(f"(path) => ({JS_NODE})(path).object.visible === false", arg=names)
    try:
        return screenshot_rgb(page, png)
    finally:
        meshcat.SetProperty(path, "visible", True)
        page.wait_for_function(f"(path) => ({JS_NODE})(path).object.visible === true", arg=names)


def blue_pixels(rgb):
    """How many pixels of `rgb` (..., 3) are in the viewer's 'passed' blue (trail, gauge)."""
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    return int(np.count_nonzero((b > r + 60) & (b > g + 30)))


def robot_xy_in_page(page):
    position = page.evaluate(JS_POSITION, ["drake", "visualizer", "robot_body"])
    assert position is not None, "the robot body is not in the page's scene tree"
    return np.array(position[:2])


def js_near(xy, distance):
    """A page predicate: the robot body is within `distance` meters of `xy`."""
    return (
        f"() => {{ const p = ({JS_POSITION})(['drake', 'visualizer', 'robot_body']); "
        f"return p !== null && Math.hypot(p[0] - ({xy[0]}), p[1] - ({xy[1]})) < "
        f"{distance}; }}"
    )


def js_moved_from(xy, distance):
    """A page predicate: the robot body is more than `distance` meters from `xy`."""
    return (
        f"() => {{ const p = ({JS_POSITION})(['drake', 'visualizer', 'robot_body']); "
        f"return Math.hypot(p[0] - ({xy[0]}), p[1] - ({xy[1]})) > {distance}; }}"
    )


@pytest.fixture
def scene(box_room):
    """(TeleopConfig fields, CLI arguments, scene name): Room1 when built, else a test box."""
    from nerfcbf_drake.scenes.scene import DEFAULT_SCENE_PATH

    if DEFAULT_SCENE_PATH.is_file():
        return {}, [], DEFAULT_SCENE_PATH.stem
    # The test box has no shipped map: ground-truth foresight, rather than a map build.
    return (
        {"scene": str(box_room), "start": BOX_START, "predictor": "ground-truth"},
        [
            "--scene",
            str(box_room),
            "--start",
            *[str(v) for v in BOX_START],
            "--predictor",
            "ground-truth",
        ],
        box_room.stem,
    )


def test_room_is_drawn_and_a_key_moves_the_robot(browser, scene, tmp_path):
    from pydrake.systems.analysis import Simulator

    from nerfcbf_drake.config import TeleopConfig
    from nerfcbf_drake.sim.diagram import build_teleop_diagram, create_context
    from nerfcbf_drake.sim.visualization import VIEW_PATH

    fields, _, scene_name = scene
    meshcat = loopback_meshcat()
    config = TeleopConfig(policy="teleop", **fields)
    diagram, systems = build_teleop_diagram(config, meshcat=meshcat)
    simulator = Simulator(diagram, create_context(diagram, systems))
    simulator.Initialize()
    simulator.AdvanceTo(0.3)
    assert systems.scene.name == scene_name
    page = open_meshcat(browser, meshcat.web_url(), scene_name)

    room = screenshot_rgb(page, tmp_path / "meshcat_room.png")
    keep_screenshot(tmp_path / "meshcat_room.png")
    bare_room = screenshot_with_hidden(page, meshcat, VIEW_PATH, tmp_path / "meshcat_bare.png")
    empty = screenshot_with_hidden(page, meshcat, "/drake", tmp_path / "meshcat_empty.png")
    # The room covers most of the view (the camera starts inside it) and is shaded, not flat.
    changed = np.abs(room - empty).sum(axis=-1) > 24
    assert changed.mean() > 0.5, f"only {changed.mean():.0%} of the pixels show the scene"
    assert room.mean(axis=-1).std() > 8.0, "the view is one flat colour"
    # The safety-filter view (frustum, h gauge) is drawn on top, in the gauge's blue.
    overlay = np.abs(room - bare_room).sum(axis=-1) > 24
    assert overlay.sum() > 2000, f"the safety-filter view covers only {overlay.sum()} pixels"
    assert blue_pixels(room[overlay]) > 100, "the blue h gauge is not visible"

    # ArrowUp in the page (no focus needed): the Meshcat server counts a button click.
    plant_context = systems.station.GetMyContextFromRoot(simulator.get_context())
    state_port = systems.station.GetOutputPort("state")
    before = state_port.Eval(plant_context).copy()
    np.testing.assert_allclose(robot_xy_in_page(page), before[:2], atol=1e-6)
    page.keyboard.press("ArrowUp")
    deadline = time.monotonic() + 5.0
    while meshcat.GetButtonClicks(FORWARD_BUTTON) < 1 and time.monotonic() < deadline:
        page.wait_for_timeout(20)
    assert meshcat.GetButtonClicks(FORWARD_BUTTON) >= 1, "the key press never reached Meshcat"
    simulator.AdvanceTo(simulator.get_context().get_time() + 1.0)
    after = state_port.Eval(plant_context).copy()
    heading = np.array([np.cos(before[3]), np.sin(before[3])])
    assert np.dot(after[:2] - before[:2], heading) > MIN_MOVE_M, (before, after)
    table = systems.logger.table()
    assert table["nominal_v_forward"].max() == pytest.approx(0.5)
    # The page shows the move: the robot body and the viewer's robot frame.
    page.wait_for_function(js_moved_from(before, MIN_MOVE_M), timeout=PAGE_TIMEOUT_MS)
    np.testing.assert_allclose(robot_xy_in_page(page), after[:2], atol=1e-6)
    np.testing.assert_allclose(
        page.evaluate(JS_POSITION, ["drake", "safety_filter", "robot"])[:2], after[:2], atol=1e-6
    )
    assert page.evaluate(JS_HAS_MESH, ["drake", "safety_filter", "trail", "pass", "0"])
    screenshot_rgb(page, tmp_path / "meshcat_moved.png")
    keep_screenshot(tmp_path / "meshcat_moved.png")
    page.close()


def _read_lines(stream, lines):
    for line in stream:
        lines.put(line)
    lines.put(None)


@pytest.mark.slow
def test_cli_teleop_key_moves_the_robot(browser, scene, tmp_path):
    _, scene_args, scene_name = scene
    out = tmp_path / "run"
    # No --duration: the interactive default, real time until Ctrl-C.
    process = subprocess.Popen(
        [
            sys.executable,
            "-u",
            "-m",
            "diagrams.room1_teleop",
            "--policy",
            "teleop",
            *scene_args,
            "--out",
            str(out),
        ],
        cwd=REPO_ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        # A test run started in the background inherits SIGINT ignored (POSIX job control),
        # and Python then installs no Ctrl-C handler: give the child the default back, so
        # the SIGINT below is the user's Ctrl-C.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    lines, output = queue.Queue(), []
    threading.Thread(target=_read_lines, args=(process.stdout, lines), daemon=True).start()
    try:
        url, deadline = None, time.monotonic() + CLI_TIMEOUT_S
        while url is None and time.monotonic() < deadline:
            try:
                line = lines.get(timeout=1.0)
            except queue.Empty:
                continue
            if line is None:
                break
            output.append(line)
            match = re.search(r"Meshcat is at (\S+)", line)
            url = match.group(1) if match else None
        assert url, "no Meshcat URL printed:\n" + "".join(output)
        page = open_meshcat(browser, url, scene_name)
        xy_before = robot_xy_in_page(page)
        for _ in range(3):  # Like a held key's auto-repeat: keeps driving.
            page.keyboard.press("ArrowUp")
            page.wait_for_timeout(300)
        page.wait_for_function(js_moved_from(xy_before, MIN_MOVE_M), timeout=PAGE_TIMEOUT_MS)
        page.close()
        process.send_signal(signal.SIGINT)  # Ctrl-C: the run stops and writes its outputs.
        process.wait(timeout=CLI_TIMEOUT_S)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    while True:
        try:
            line = lines.get(timeout=2.0)
        except queue.Empty:
            break
        if line is None:
            break
        output.append(line)
    assert process.returncode == 130, "".join(output)  # Stopped by Ctrl-C, outputs written.
    assert any(line.strip() == "stopped" for line in output), "".join(output)
    with open(out / "log.csv") as f:
        rows = list(csv.DictReader(f))
    xy = np.array([[float(r["x"]), float(r["y"])] for r in rows])
    yaw0 = float(rows[0]["yaw"])
    nominal = np.array([float(r["nominal_v_forward"]) for r in rows])
    assert nominal.max() == pytest.approx(0.5), "the key never reached the policy"
    # log.csv's last row is the state at the last tick's decision, which can trail the pose the
    # page showed by one period of driving (0.5 m/s for 0.1 s): the page saw > MIN_MOVE_M.
    assert np.dot(xy[-1] - xy[0], [np.cos(yaw0), np.sin(yaw0)]) > MIN_MOVE_M - 0.5 * 0.1
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["collided"] is False


@pytest.mark.slow
def test_a_nan_slider_value_shows_as_nan_not_the_last_value(browser):

    meshcat = loopback_meshcat()
    label = "CBF h now"
    meshcat.AddSlider(label, -3.0, 3.0, 0.001, 0.0)
    meshcat.SetSliderValue(label, 1.5)
    page = browser.new_page()
    try:
        page.goto(meshcat.web_url())
        page.wait_for_function(JS_CONNECTED, timeout=PAGE_TIMEOUT_MS)
        # The slider's number box is the last text input of the controls panel.
        shown = "() => Array.from(document.querySelectorAll('input[type=text]')).pop().value"
        page.wait_for_function(f"() => ({shown})() === '1.5'", timeout=PAGE_TIMEOUT_MS)
        meshcat.SetSliderValue(label, float("nan"))  # What SafetyFilterViewer sends for NaN.
        page.wait_for_function(f"() => ({shown})() === 'NaN'", timeout=PAGE_TIMEOUT_MS)
    finally:
        page.close()


BACK_KEYS = (
    ("ArrowDown", "Back (Down)", [-2.0, 0.0, 1.0, 0.0], (-1.0, 0.0)),  # wall x = -3.
    ("KeyA", "Strafe left (A)", [0.0, 1.0, 1.0, 0.0], (0.0, 1.0)),
)  # wall y = +2.


@pytest.mark.slow
@pytest.mark.parametrize("key,button,start,direction", BACK_KEYS, ids=["back", "strafe"])
def test_holding_back_or_strafe_toward_a_wall_stops_short_of_it(
    browser, box_room, tmp_path, key, button, start, direction
):
    """The default (full) rig in the real page: holding Back, or Strafe left, 1 m from a wall
    the front camera cannot see drives the robot towards it and the filter stops it short,
    judged by the true clearance (the evaluator's mesh distance, never the filter's view)."""
    from pydrake.systems.analysis import Simulator

    from nerfcbf_drake.config import TeleopConfig
    from nerfcbf_drake.sim.diagram import build_teleop_diagram, create_context

    meshcat = loopback_meshcat()
    config = TeleopConfig(
        policy="teleop", scene=str(box_room), start=start, predictor="ground-truth"
    )
    assert config.rig != "front"  # The teleop default is the full rig.
    diagram, systems = build_teleop_diagram(config, meshcat=meshcat)
    simulator = Simulator(diagram, create_context(diagram, systems))
    simulator.Initialize()
    simulator.AdvanceTo(0.2)
    page = open_meshcat(browser, meshcat.web_url(), box_room.stem)
    xy0 = robot_xy_in_page(page)
    clicks = 0
    for _ in range(16):  # Held: a press every 0.3 s of simulated time (within TELEOP_HOLD_S).
        page.keyboard.press(key)
        clicks += 1
        deadline = time.monotonic() + 5.0
        while meshcat.GetButtonClicks(button) < clicks and time.monotonic() < deadline:
            page.wait_for_timeout(10)
        assert meshcat.GetButtonClicks(button) >= clicks, "the key press never reached Meshcat"
        simulator.AdvanceTo(simulator.get_context().get_time() + 0.3)
    table = systems.logger.table()
    xy = np.stack([table["x"], table["y"]], axis=1)
    travelled = float(np.dot(xy[-1] - xy[0], direction))
    assert travelled > 0.5, f"the key drove only {travelled:.2f} m towards the wall"
    assert table["intervened"].sum() > 0  # The filter acted ...
    clearance = np.asarray(table["true_clearance"])
    assert clearance.min() > 0.0, f"true clearance reached {clearance.min():.3f} m"  # ... in time.
    # Stopped: the last second barely moves although the key is still held.
    assert np.linalg.norm(xy[-1] - xy[-11]) < 0.05
    # The page shows where the robot stopped, once Meshcat's last updates have arrived (the
    # clean-clone CI once read the page 0.19 m behind the simulation right after the run).
    page.wait_for_function(js_moved_from(xy0, 0.5), timeout=PAGE_TIMEOUT_MS)
    page.wait_for_function(js_near(xy[-1], 0.06), timeout=PAGE_TIMEOUT_MS)
    np.testing.assert_allclose(robot_xy_in_page(page), xy[-1], atol=0.06)
    page.close()


QUADROTOR_START = [0.0, 0.0, 1.25, 0.0]  # Mid-height in the 2.5 m high test box room.


def _hold_key(page, meshcat, simulator, key, button, presses, clicks):
    """Presses `key` every 0.3 s of simulated time (a held key), `presses` times, the button
    having `clicks` clicks before."""
    for _ in range(presses):
        page.keyboard.press(key)
        clicks += 1
        deadline = time.monotonic() + 5.0
        while meshcat.GetButtonClicks(button) < clicks and time.monotonic() < deadline:
            page.wait_for_timeout(10)
        assert meshcat.GetButtonClicks(button) >= clicks, "the key press never reached Meshcat"
        simulator.AdvanceTo(simulator.get_context().get_time() + 0.3)


@pytest.mark.slow
def test_quadrotor_flown_up_and_down_stops_short_of_ceiling_and_floor(browser, box_room):
    """The quadrotor in the real page with ground truth: holding R (up) climbs it toward the
    ceiling, then holding F (down) descends it toward the floor; the filter stops it short of
    both, judged by the true clearance of its collision spheres (never the filter's view)."""
    from pydrake.systems.analysis import Simulator

    from nerfcbf_drake.config import TeleopConfig
    from nerfcbf_drake.sim.diagram import build_teleop_diagram, create_context

    meshcat = loopback_meshcat()
    config = TeleopConfig(
        robot="quadrotor",
        policy="teleop",
        scene=str(box_room),
        start=QUADROTOR_START,
        predictor="ground-truth",
    )
    diagram, systems = build_teleop_diagram(config, meshcat=meshcat)
    d_c = config.resolved().cbf.d_c
    simulator = Simulator(diagram, create_context(diagram, systems))
    simulator.Initialize()
    simulator.AdvanceTo(0.2)
    page = open_meshcat(browser, meshcat.web_url(), box_room.stem, body="quadrotor_body")
    body_in_page = ["drake", "visualizer", "quadrotor_body"]
    lo, hi = systems.scene.bounds
    floor, ceiling = float(lo[2]), float(hi[2])

    _hold_key(page, meshcat, simulator, "KeyR", "Up (R)", 12, 0)
    up = systems.logger.table()
    z_top = float(np.max(up["z"]))
    assert z_top > QUADROTOR_START[2] + 0.5, f"R climbed only to z = {z_top:.2f} m"
    # Stopped under the ceiling, within d_c + 0.15 m of it (camera centre to surface).
    assert np.ptp(np.asarray(up["z"])[-10:]) < 0.03, "still climbing with R held"
    assert ceiling - z_top < d_c + 0.15 and ceiling - z_top > 0.0
    page.wait_for_function(
        f"() => ({JS_POSITION})({json.dumps(body_in_page)})[2] > {z_top - 0.05}",
        timeout=PAGE_TIMEOUT_MS,
    )

    _hold_key(page, meshcat, simulator, "KeyF", "Down (F)", 18, 0)
    table = systems.logger.table()
    z = np.asarray(table["z"])
    z_bottom = float(z[len(up["z"]) :].min())
    assert z_bottom < QUADROTOR_START[2] - 0.5, f"F descended only to z = {z_bottom:.2f} m"
    assert np.ptp(z[-10:]) < 0.03, "still descending with F held"
    assert z_bottom - floor < d_c + 0.15 and z_bottom - floor > 0.0
    assert np.sum(table["intervened"]) > 0  # The filter acted, ...
    clearance = np.asarray(table["true_clearance"])
    assert clearance.min() > 0.0, f"true clearance reached {clearance.min():.3f} m"  # ... in time.
    # The body's 100 Hz path, its five spheres at their full attitude, never touches either.
    times, X_WB, spheres = systems.scored_body()
    assert len(times) >= 10 * len(z)  # Sampled at 100 Hz, ten times the ticks.
    distance = systems.evaluator.mesh_distance.distance
    body_clearance = systems.robot.collision.clearance(distance, X_WB)
    assert body_clearance.min() > 0.0, f"the body came {body_clearance.min():.3f} m close"
    # The page shows the body where the simulation stopped it.
    final = np.asarray(X_WB[-1])[:3, 3]
    page.wait_for_function(
        f"() => {{ const p = ({JS_POSITION})({json.dumps(body_in_page)}); "
        f"return p !== null && Math.abs(p[2] - ({final[2]})) < 0.03; }}",
        timeout=PAGE_TIMEOUT_MS,
    )
    page.close()
