"""One episode of the teleop safety-filter loop: build the diagram, simulate it, collect metrics.

The command-line tools (`diagrams.room1_teleop`), the paper experiments, the map evaluation's
worst-case runs (`worst_case_trajectories`) and campaigns all run episodes through
`run_episode`, so an episode means the same thing everywhere.

Before anything is built, `run_episode` checks what a user can get wrong and a long build
would only find out later: the start pose lies in the scene's free space
(`preflight.check_start_pose`) and `--out` is a writable directory. While it runs, the log
rows stream into `out/log.csv.partial`; whatever ends the simulation (its duration, Ctrl-C,
SIGTERM under `terminate_as_interrupt`, an exception) the steps simulated so far are written
with metrics.json, whose `status` says which: `completed`, `interrupted` (with
`interrupted_by`: SIGINT or SIGTERM) or `error` (with `error`: the message), beside the
requested and the reached duration. An exception, or the interrupt (`EpisodeInterrupted`,
carrying the metrics), is raised again after the outputs are written, so whoever runs
episodes stops with it.
"""

import logging
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Dict, Optional, Sequence, Tuple

import numpy as np

from nerfcbf_drake import thread_budget
from nerfcbf_drake.errors import Interrupted, Terminated, interrupt_signal, one_line
from nerfcbf_drake.errors import terminate_as_interrupt as terminate_as_interrupt

if TYPE_CHECKING:  # The diagram is imported when an episode runs, not with this module.
    from pydrake.geometry import Meshcat, RenderEngine
    from pydrake.systems.framework import Diagram, DiagramBuilder

    from nerfcbf_drake.config import TeleopConfig
    from nerfcbf_drake.scenes.scene import Scene
    from nerfcbf_drake.sim.diagram import TeleopSystems

STATUS_COMPLETED = "completed"
STATUS_INTERRUPTED = "interrupted"  # Ctrl-C or SIGTERM.
STATUS_ERROR = "error"  # An exception stopped the simulation.

_log = logging.getLogger(__name__)


class EpisodeInterrupted(Interrupted):
    """An episode stopped by Ctrl-C, SIGTERM or SIGHUP (`signal_name`), raised after its
    outputs were written; `metrics` is what `run_episode` would have returned."""

    def __init__(self, signal_name: str, metrics: dict) -> None:
        super().__init__(f"episode interrupted by {signal_name}", signal_name)
        self.metrics = metrics


def run_episode(
    config: "TeleopConfig",
    meshcat: Optional["Meshcat"] = None,
    on_started: Optional[Callable[["TeleopSystems"], None]] = None,
    scene: Optional["Scene"] = None,
    render_engine: Optional["RenderEngine"] = None,
    watchers: Sequence[Callable[["DiagramBuilder", "TeleopSystems"], None]] = (),
) -> Tuple[dict, "TeleopSystems"]:
    """Checks, builds and simulates the diagram; returns (metrics dict, TeleopSystems).

    `scene`, an already loaded `scene.Scene`, saves re-reading `config.scene`;
    `render_engine`, `drake_render.make_scene_render_engine(scene)`, saves loading its meshes;
    `watchers` add systems that watch the loop (see `diagram.build_teleop_diagram`).

    Raises:
        UserError: a bad start pose or `--out`, before anything is built.
        OutputError: an output could not be written (a full disk); says what was kept.
        EpisodeInterrupted: Ctrl-C or SIGTERM stopped the simulation, after the outputs
            were written.
        Exception: whatever stopped the simulation, after the outputs were written.
    """
    from nerfcbf_drake.evaluation.metrics import (
        compute_metrics,
        stream_run_outputs,
        write_run_outputs,
    )
    from nerfcbf_drake.sim.diagram import build_teleop_diagram

    config = config.validate().resolved()  # The robot's defaults written in.
    scene, render_engine = _checked_scene(config, scene, render_engine)
    diagram, systems = build_teleop_diagram(
        config, meshcat=meshcat, scene=scene, render_engine=render_engine, watchers=watchers
    )
    if config.out:
        stream_run_outputs(config.out, systems.logger)
    end = _simulate(config, diagram, systems, on_started)
    extra = _episode_extra(config, systems, end)
    if config.out:
        metrics = write_run_outputs(
            config.out,
            systems.logger,
            systems.evaluator.mesh_distance,
            extra,
            body=systems.scored_body(),
        )
    elif systems.logger.rows:
        metrics = compute_metrics(
            systems.logger.table(), systems.evaluator.mesh_distance, body=systems.scored_body()
        )
        metrics.update(extra)
    else:
        metrics = {"steps": 0, **extra}
    if end.status == STATUS_INTERRUPTED:
        raise EpisodeInterrupted(end.stopped_by, metrics)
    if end.failure is not None:
        if config.out:
            _log.warning(
                "the simulation stopped at t = %.2f s with an error; the %d steps "
                "simulated are in %s",
                end.sim_s,
                len(systems.logger.rows),
                config.out,
            )
        raise end.failure
    return metrics, systems


def _checked_scene(
    config: "TeleopConfig", scene: Optional["Scene"], render_engine: Optional["RenderEngine"]
) -> Tuple["Scene", Optional["RenderEngine"]]:
    """The episode's scene (with its boxes) and the render engine still valid for it, after
    the checks a long build would only find out later: the config, the start pose, `--out`.

    Raises:
        UserError: a bad start pose or `--out`.
    """
    from nerfcbf_drake.cache import check_writable
    from nerfcbf_drake.scenes.boxes import scene_with_boxes
    from nerfcbf_drake.scenes.scene import default_start_pose, load_scene
    from nerfcbf_drake.sim.preflight import check_start_pose

    config.validate()
    loaded = scene or load_scene(config.scene or None, up=config.scene_up)
    scene = scene_with_boxes(loaded, config.boxes)
    if scene is not loaded:
        render_engine = None  # An engine of the scene without the boxes would not show them.
    check_start_pose(
        scene,
        config.start if config.start else default_start_pose(scene),
        allow_unsafe=config.allow_unsafe_start,
    )
    if config.out:
        check_writable(config.out, "output directory (--out)")
    return scene, render_engine


@dataclass
class _SimulationEnd:
    """How and when an episode's simulation ended."""

    status: str  # STATUS_COMPLETED, STATUS_INTERRUPTED or STATUS_ERROR.
    failure: Optional[Exception]  # What stopped it (STATUS_ERROR).
    stopped_by: str  # The signal that interrupted it (STATUS_INTERRUPTED), else "".
    sim_s: float  # Simulated seconds reached.
    wall_s: float  # Wall seconds of the simulation alone.
    stop_s: float  # Wall seconds waiting for the mapping thread after the end.


def _simulate(
    config: "TeleopConfig",
    diagram: "Diagram",
    systems: "TeleopSystems",
    on_started: Optional[Callable[["TeleopSystems"], None]],
) -> _SimulationEnd:
    """Simulates until `config.duration` (or Ctrl-C when it is infinite), catching what ends
    it early (an interrupt or an exception: the outputs are written before it is raised)."""
    from pydrake.systems.analysis import Simulator

    from nerfcbf_drake.sim.diagram import create_context

    simulator = Simulator(diagram, create_context(diagram, systems))
    simulator.set_target_realtime_rate(0.0 if config.headless else config.realtime_rate)
    status, failure, stopped_by = STATUS_COMPLETED, None, ""
    wall_start = time.perf_counter()
    restore_threads = thread_budget.enter_episode()  # Torch's threads, for the simulation.
    try:
        simulator.Initialize()
        if on_started is not None:
            on_started(systems)
        wall_start = time.perf_counter()
        if math.isfinite(config.duration):
            simulator.AdvanceTo(config.duration)
        else:
            while True:  # Until Ctrl-C.
                simulator.AdvanceTo(simulator.get_context().get_time() + 1.0)
    except KeyboardInterrupt as e:
        status = STATUS_INTERRUPTED
        stopped_by = interrupt_signal(e)  # SIGINT: Ctrl-C.
        print("\nterminated" if isinstance(e, Terminated) else "\nstopped", flush=True)
    except Exception as e:
        status, failure = STATUS_ERROR, e
    finally:
        wall_end = time.perf_counter()  # The simulation's end (not the mapping thread's).
        if systems.slam is not None:
            systems.slam.stop()  # Let the mapping thread finish its step before exit.
        stop_s = time.perf_counter() - wall_end
        restore_threads()
    sim_s = simulator.get_context().get_time()
    return _SimulationEnd(status, failure, stopped_by, sim_s, wall_end - wall_start, stop_s)


def _episode_extra(
    config: "TeleopConfig", systems: "TeleopSystems", end: _SimulationEnd
) -> Dict[str, Any]:
    """metrics.json's entries beside the log's metrics: how the episode ended, its settings,
    its times, the controller's own, SLAM's and the optimality gap's."""
    sim_s, wall_s = end.sim_s, end.wall_s
    extra: Dict[str, Any] = {
        "status": end.status,
        "duration_requested_s": config.duration,  # inf (until stopped) is written as null.
        "duration_reached_s": sim_s,
        "robot": config.robot,
        "dynamics": config.model,  # The top-level model (for a planar robot, its name).
        "policy": config.policy,
        "predictor": config.predictor,
        "controller": config.controller,
        "depth_noise": config.depth_noise.preset,
        "frame_drop": config.depth_noise.frame_drop,
        "latency_ms": config.depth_noise.latency_ms,
        "d_c": config.cbf.d_c,  # The robot's default (`Robot.default_d_c`) unless given.
        "alpha": config.cbf.alpha,
        "beta": config.cbf.beta,
        "batch_size": config.cbf.batch_size,
        "seed": config.seed,
        "scene": systems.scene.name,
        # The world (and so `start` and log.csv) is the scene file's frame minus this offset.
        "scene_offset_m": [float(v) for v in systems.scene.offset],
        "start": [float(v) for v in systems.start_state[:4]],
        "sim_seconds": sim_s,
        "wall_seconds": wall_s,
        "real_time_factor": sim_s / wall_s if wall_s > 0 else math.inf,
    }
    # The robot's model, collision body, measured tracking bound and default d_c.
    extra["robot_description"] = systems.robot.describe()
    if systems.robot.plant_is_model:
        extra["tracking_error_max_m"] = 0.0  # The plant is the model: tracking is exact.
    controller = systems.safety_filter.episode_metrics()
    if controller:
        extra["controller"] = controller
    if end.status == STATUS_INTERRUPTED:
        extra["interrupted_by"] = end.stopped_by
    if end.failure is not None:
        extra["error"] = f"{type(end.failure).__name__}: {one_line(end.failure)}"
    if systems.slam is not None and systems.slam.update_ms:
        extra["slam_update_ms_median"] = float(np.median(systems.slam.update_ms))
        # The mapping side's throughput over the simulation's wall-clock time.
        extra.update(systems.slam.core.stats.summary(wall_s))
        extra["mapping_keyframes_dropped"] = systems.slam.core.inbox.dropped
        extra["mapping_stop_s"] = end.stop_s  # Waiting for the mapping thread after the end.
        extra["map_version"] = int(systems.slam.core.map.version)
        margin = systems.slam.margin  # The online margin refresh (slam.online_margin).
        extra["margin_checkpoint_m"] = margin.checkpoint_margin
        extra["margin_final_m"] = float(systems.slam.core.map.margin)
        extra["margin_max_m"] = margin.max_margin
        extra["margin_live_scores"] = len(margin.scores)
    if config.gap_steps > 0 and systems.logger.rows:
        extra.update(_optimality_gap(config, systems))
    return extra


def _optimality_gap(config: "TeleopConfig", systems: "TeleopSystems") -> dict:
    """metrics.json's optimality-gap entries (`evaluation.optimality`) of a ground-truth run
    of a CBF; `gap_note` says why there are none otherwise."""
    from nerfcbf_drake.evaluation.optimality import gap_summary, optimality_gaps

    search = getattr(systems.safety_filter, "cbf", None)
    predictor = getattr(getattr(search, "barrier", None), "predictor", None)
    if config.predictor != "ground-truth" or search is None or predictor is None:
        return {"gap_steps": 0, "gap_note": "measured with ground-truth foresight only"}
    gaps = optimality_gaps(search, predictor, systems.logger.table(), config.gap_steps)
    return gap_summary(gaps)


def worst_case_trajectories(
    scene: "Scene",
    dynamics: Sequence[str] = ("single", "double"),
    duration: float = 10.0,
    magnitude: float = 1.0,
    seed: int = 0,
) -> Dict[str, np.ndarray]:
    """True CBF-camera poses along the paper's worst-case runs, one run per dynamics model.

    Each run is `python -m diagrams.room1_teleop --headless --policy forward`: from the
    scene's default start pose, full `magnitude` (m/s, or m/s^2 when accelerating) straight
    at the wall it faces, filtered by the visual CBF with ground-truth foresight (so the path
    does not depend on the map under test). One pose per control tick, taken where the logger
    records the state: the pose the CBF camera saw when the filter decided. The map
    evaluation (`diagrams.evaluate_map`) compares a map with the truth along these poses.

    Returns:
        dict dynamics name -> (N, 4, 4) X_WC, N = duration * 10 Hz.
    """
    from nerfcbf_drake.config import TeleopConfig
    from nerfcbf_drake.safety.cbf import CbfConfig
    from nerfcbf_drake.sensing.camera import planar_poses_to_X_WC

    out = {}
    for name in dynamics:
        config = TeleopConfig(
            robot=name,
            policy="forward",
            predictor="ground-truth",
            duration=duration,
            headless=True,
            seed=seed,
            rig="front",
            forward_magnitude=magnitude,
            cbf=CbfConfig(search="paper"),  # The paper's runs, as the paper searched them.
        )
        _, systems = run_episode(config, scene=scene)
        table = systems.logger.table()
        poses = np.stack([table[k] for k in ("x", "y", "z", "yaw")], axis=1)
        out[name] = planar_poses_to_X_WC(poses)
    return out
