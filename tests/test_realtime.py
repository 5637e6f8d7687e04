"""The control loop never waits for mapping, and the loop's time is measured in its parts."""

import time

import numpy as np
import pytest
from box_rooms import small_box_map, small_box_scene
from pydrake.systems.analysis import Simulator
from test_nerf_slam_system import TRUE_START, images

from nerfcbf_drake import thread_budget
from nerfcbf_drake.nerf.checkpoint import load_map, save_map
from nerfcbf_drake.nerf.train import MapTrainer
from nerfcbf_drake.robots.dynamics import make_model
from nerfcbf_drake.sensing.camera import cbf_camera_config
from nerfcbf_drake.sensing.drake_render import SceneRenderer
from nerfcbf_drake.slam.core import MappingConfig, NerfSlamCore
from nerfcbf_drake.slam.handoff import MappingInbox
from nerfcbf_drake.slam.system import NerfSlam
from nerfcbf_drake.timing import (
    CONTROL_PERIOD_S,
    LOOP_TIMING_NAMES,
    SLAM_TIMING_NAMES,
    loop_timing,
    loop_timing_summary,
)

SLOW_STEP_S = 1.0  # The mapping thread's training step, made this slow.
TICKS = 16  # Control steps simulated (back to back: no real-time pacing).
# A control step's own bound: far below the slow step it must not wait for. Its own work is
# tens of ms on an idle machine; on the shared 2 cores at load 15 it took up to 0.23 s.
STEP_BOUND_MS = 400.0


@pytest.fixture(scope="module")
def box():
    camera = cbf_camera_config()
    return small_box_map(), SceneRenderer(small_box_scene(), camera), camera


def standing_system(box, tmp_path, mapping):
    """NerfSlam on a copy of the box map, every frame a keyframe, one training step per call."""
    nerf_map = load_map(save_map(box[0], tmp_path / "box_map.pt"))
    _, renderer, camera = box
    core = NerfSlamCore(
        nerf_map, camera, mapping=MappingConfig(keyframe_every=1, iterations_per_call=1)
    )
    system = NerfSlam(make_model("single"), core, TRUE_START, mapping=mapping)
    context = system.CreateDefaultContext()
    color, depth = images(renderer, TRUE_START)
    system.GetInputPort("color_image").FixValue(context, color)
    system.GetInputPort("depth_image").FixValue(context, depth)
    system.GetInputPort("applied_command").FixValue(context, np.zeros(3))
    return system, context


def test_the_control_step_never_waits_for_a_slow_training_step(box, tmp_path, monkeypatch):
    """With every training step taking a second (and the map lock with it), each control
    step stays far below that, while its keyframes wait in the inbox and are inserted and
    fused once the step is done."""
    held = []  # (start, end) of each training step, wall clock.
    original = MapTrainer.step

    def slow_step(self, *args, **kwargs):
        start = time.perf_counter()
        time.sleep(SLOW_STEP_S)
        out = original(self, *args, **kwargs)
        held.append((start, time.perf_counter()))
        return out

    monkeypatch.setattr(MapTrainer, "step", slow_step)
    system, context = standing_system(box, tmp_path, "thread")
    core = system.core
    simulator = Simulator(system, context)
    ticks, total_ms, waiting = [], [], []
    try:
        for k in range(TICKS):
            start = time.perf_counter()
            simulator.AdvanceTo((k + 0.5) * CONTROL_PERIOD_S)
            ticks.append((start, time.perf_counter()))
            timing = system.GetOutputPort("timing").Eval(context)
            total_ms.append(timing[SLAM_TIMING_NAMES.index("total_ms")])
            waiting.append(core.inbox.keyframes)
    finally:
        system.stop()  # Waits for the step in progress, then inserts what is still queued.
    # Ticks ran while the mapping thread was inside a slow step (holding the map lock)...
    during = [k for k, (a, b) in enumerate(ticks) if any(s <= a and b <= e for s, e in held)]
    assert len(during) >= 3, (ticks, held)
    # ...and never waited for it (the first tick, before any mapping, builds the map's first
    # snapshot: a cold start)...
    assert max(total_ms[1:]) < STEP_BOUND_MS, total_ms
    # ...while their keyframes waited in the inbox, to be inserted and fused after it.
    assert max(waiting[k] for k in during) >= 2, waiting
    assert core.keyframe_count == TICKS and core.stats.keyframes_fused == TICKS
    assert max(core.stats.handoff_latency_s) > 0.5 * SLOW_STEP_S
    assert core.stats.training_steps >= 1


def test_inline_mapping_does_everything_in_the_step(box, tmp_path):
    """`inline` inserts, fuses and trains each keyframe within its own control step."""
    system, context = standing_system(box, tmp_path, "inline")
    simulator = Simulator(system, context)
    for k in range(3):
        simulator.AdvanceTo((k + 0.5) * CONTROL_PERIOD_S)
        assert system.core.keyframe_count == k + 1
        assert system.core.stats.training_steps == k + 1
        assert len(system.core.inbox) == 0
        timing = system.GetOutputPort("timing").Eval(context)
        handoff = timing[SLAM_TIMING_NAMES.index("handoff_ms")]
        assert handoff > 0.0  # The mapping work is timed as the step's hand-off.
    assert system.core.map.version >= 3


def test_the_inbox_keeps_order_and_drops_the_oldest_keyframe_when_full():
    inbox = MappingInbox(capacity=2)
    color, depth = np.zeros((2, 2, 3), np.uint8), np.ones((2, 2), np.float32)
    for k in range(3):
        inbox.put_keyframe(color, depth + k, np.eye(4))
    inbox.put_cover(np.eye(4))
    assert inbox.dropped == 1 and inbox.keyframes == 2 and inbox.cover_pending
    items = inbox.take()
    assert [item.keyframes for item in items] == [1, 1, 0]
    np.testing.assert_array_equal([item.depth[0, 0] for item in items[:2]], [2.0, 3.0])
    assert inbox.keyframes == 0 and not inbox.cover_pending and len(inbox) == 0


def test_loop_timing_adds_the_parts_up():
    slam = np.array([2.0, 10.0, 0.5, 12.5])  # sensing, tracking, hand-off, total.
    filt = np.array([1.0, 6.0, 8.0])  # sensing, foresight, total.
    row = dict(zip(LOOP_TIMING_NAMES, loop_timing(slam, filt)))
    np.testing.assert_allclose(
        [row[n] for n in LOOP_TIMING_NAMES], [20.5, 3.0, 10.0, 0.5, 6.0, 1.0]
    )
    # Without SLAM: the filter's own parts, tracking and hand-off do not exist.
    row = dict(zip(LOOP_TIMING_NAMES, loop_timing(None, filt)))
    np.testing.assert_allclose(row["loop_total_ms"], 8.0)
    assert np.isnan(row["loop_tracking_ms"]) and np.isnan(row["loop_handoff_ms"])
    summary = loop_timing_summary(
        {"loop_total_ms": np.arange(1.0, 101.0), "loop_tracking_ms": np.full(100, np.nan)}
    )
    np.testing.assert_allclose(
        [summary[f"loop_total_ms_{k}"] for k in ("p50", "p95", "p99", "max")],
        [50.5, 95.05, 99.01, 100.0],
    )
    assert summary["loop_tracking_ms_p50"] is None and summary["loop_search_ms_max"] is None


def test_the_thread_budget_splits_the_cores_and_is_restored():
    import torch

    assert thread_budget.budget_for(2, n_cores=2).foresight_threads == 1
    assert thread_budget.budget_for(1, n_cores=2).foresight_threads == 2
    assert thread_budget.budget_for(4, n_cores=2).foresight_threads == 1
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        restore = thread_budget.enter_episode(thread_budget.ThreadBudget(torch_threads=1))
        assert torch.get_num_threads() == 1
        restore()
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
