"""Drive a robot through Room1 with a vision-based safety filter between you and the robot.

    python -m diagrams.room1_teleop                 # interactive: open the printed Meshcat URL
    python -m diagrams.room1_teleop --headless --policy forward --duration 10 --out out/run

Interactive mode runs in real time until stopped (Ctrl-C). Keys in the Meshcat page: arrows or
W/S to drive, A/D to strafe, Left/Right to turn, Space to stop. `--config FILE` reads a YAML
`TeleopConfig` (see nerfcbf_drake/config.py); flags given on the command line override it.

Bad input (a config value, file, start pose or --out) prints one line `error: ...` and exits
with status 2 before anything is built. However a run ends (its duration, Ctrl-C, SIGTERM, an
error), the steps simulated are written to --out, and metrics.json's `status` says which.
"""

import argparse
import json
import logging
import sys

from nerfcbf_drake.config import MAP_STORAGES, load_config
from nerfcbf_drake.errors import cli_main
from nerfcbf_drake.evaluation.metrics import json_safe
from nerfcbf_drake.registry import CONTROLLERS, MAPPING_MODES, POLICIES, PREDICTORS, RIGS
from nerfcbf_drake.robots.dynamics import MODELS
from nerfcbf_drake.safety.search import SEARCHES
from nerfcbf_drake.scenes.scene import UP_AXES
from nerfcbf_drake.sensing.depth_noise import PRESETS
from nerfcbf_drake.sim.episode import run_episode, terminate_as_interrupt


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__.split("\n")[1], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--config", help="YAML file with a TeleopConfig")
    p.add_argument(
        "--headless", action="store_true", default=None, help="no Meshcat, no real-time pacing"
    )
    p.add_argument("--duration", type=float, help="seconds of simulated time (default: forever)")
    p.add_argument("--dynamics", choices=sorted(MODELS))
    p.add_argument("--policy", choices=POLICIES.names, help=POLICIES.help_text())
    p.add_argument(
        "--predictor", choices=PREDICTORS.names, help="foresight: " + PREDICTORS.help_text()
    )
    p.add_argument(
        "--controller",
        choices=CONTROLLERS.names,
        help="safety system between the policy and the plant: " + CONTROLLERS.help_text(),
    )
    p.add_argument(
        "--mapping",
        choices=MAPPING_MODES.names,
        help="online mapping of the NeRF: " + MAPPING_MODES.help_text(),
    )
    p.add_argument(
        "--rig",
        choices=RIGS.names,
        help="depth cameras on the body (default: ring4-tall): " + RIGS.help_text(),
    )
    p.add_argument("--d-c", dest="d_c", type=float, help="minimum safe clearance, meters")
    p.add_argument("--alpha", type=float, help="CBF rate in (0, 1)")
    p.add_argument("--beta", type=float, help="velocity weight of the double-integrator CBF")
    p.add_argument("--batch-size", dest="batch_size", type=int, help="candidates per batch")
    p.add_argument(
        "--search",
        choices=SEARCHES,
        help="the filter's command search: boundary (default; deterministic, warm-started) "
        "or paper (the paper's Gaussian batches)",
    )
    p.add_argument("--seed", type=int)
    p.add_argument(
        "--gap-steps",
        dest="gap_steps",
        type=int,
        metavar="N",
        help="after a ground-truth run, measure the optimality gap at up to N intervened steps",
    )
    p.add_argument(
        "--depth-noise",
        dest="depth_noise",
        choices=sorted(PRESETS),
        help="the CBF camera as a real depth sensor (default: none, Drake's render)",
    )
    p.add_argument(
        "--frame-drop",
        dest="frame_drop",
        type=float,
        metavar="P",
        help="probability that a depth frame is never delivered",
    )
    p.add_argument(
        "--latency-ms",
        dest="latency_ms",
        type=float,
        metavar="MS",
        help="depth frame delivery delay (taken in whole 100 ms periods, rounded up)",
    )
    p.add_argument(
        "--scene",
        help="room file: OBJ, PLY, STL, glTF/GLB, SDF or URDF, or a "
        "shipped scene's name: room1, multiroom, corridor_poles, office "
        "(default: Room1)",
    )
    p.add_argument(
        "--scan-radius",
        dest="scan_radius",
        type=float,
        metavar="M",
        help="meters from the start a map build explores when the scene has no "
        "map yet (default 0: the scene's diagonal, at most 15 m)",
    )
    p.add_argument(
        "--fixed-map-window",
        dest="map_window",
        action="store_false",
        default=None,
        help="keep the NeRF map's grid where its build put it (default: it follows "
        "the robot past that region; beyond a fixed one the robot sees a wall)",
    )
    p.add_argument(
        "--map-storage",
        dest="map_storage",
        choices=MAP_STORAGES,
        help="what the NeRF renderer reads: the dense grid, or 8^3 blocks near "
        "surfaces (the same depths; less memory in open or large maps; "
        "default: dense); a map built on first use with 'blocks' is a block "
        "build (SDF and colour on blocks), cached apart",
    )
    p.add_argument(
        "--map",
        help="NeRF map checkpoint (default: the scene's shipped map); one "
        "built for an earlier version of the scene loads with a warning",
    )
    p.add_argument(
        "--scene-up",
        dest="scene_up",
        choices=UP_AXES,
        help="the scene file's up axis; y rotates a y-up file into z-up (default: z)",
    )
    p.add_argument(
        "--start",
        type=float,
        nargs=4,
        metavar=("X", "Y", "Z", "YAW"),
        help="start pose (default: the scene's, ~2.5 m from a wall, facing it)",
    )
    p.add_argument("--out", help="directory for metrics.json and log.csv")
    p.add_argument("--realtime-rate", dest="realtime_rate", type=float)
    p.add_argument(
        "--allow-unsafe-start",
        dest="allow_unsafe_start",
        action="store_true",
        default=None,
        help="start even if the start pose is not in free space "
        "(inside furniture, a wall, outside the room): a warning, not an error",
    )
    return p.parse_args(argv)


def config_from_args(args):
    config = load_config(args.config)
    for key in (
        "headless",
        "duration",
        "dynamics",
        "policy",
        "predictor",
        "controller",
        "mapping",
        "map",
        "rig",
        "seed",
        "scene",
        "scene_up",
        "scan_radius",
        "out",
        "realtime_rate",
        "map_window",
        "map_storage",
        "allow_unsafe_start",
        "gap_steps",
    ):
        value = getattr(args, key)
        if value is not None:
            setattr(config, key, value)
    if args.start is not None:
        config.start = list(args.start)
    for key in ("d_c", "alpha", "beta", "batch_size", "search"):
        value = getattr(args, key)
        if value is not None:
            setattr(config.cbf, key, value)
    for key, field_name in (
        ("depth_noise", "preset"),
        ("frame_drop", "frame_drop"),
        ("latency_ms", "latency_ms"),
    ):
        value = getattr(args, key)
        if value is not None:
            setattr(config.depth_noise, field_name, value)
    return config.validate()


@cli_main
def main(argv=None):
    """Exit status 0 (completed or stopped), 2 (a user error: one line on stderr), 130
    (stopped before the simulation started, e.g. during a map build, so nothing was kept)."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    config = config_from_args(parse_args(argv))
    meshcat = None
    if not config.headless:
        from pydrake.geometry import Meshcat

        meshcat = Meshcat()
        print(f"Meshcat is at {meshcat.web_url()} (open it in a browser)", flush=True)
    try:
        with terminate_as_interrupt():  # SIGTERM stops the run like Ctrl-C; outputs are kept.
            metrics, _ = run_episode(config, meshcat)
    except KeyboardInterrupt:  # run_episode handles it once the simulation runs.
        print("stopped before the run was simulated and written", file=sys.stderr)
        return 130
    summary = {
        k: metrics[k]
        for k in (
            "status",
            "collided",
            "min_true_depth_m",
            "min_true_clearance_m",
            "max_intervention",
            "intervened_steps",
            "infeasible_steps",
            "steps",
            "step_ms_median",
            "real_time_factor",
        )
        if k in metrics
    }
    print(json.dumps(json_safe(summary), indent=2))
    if config.out:
        print(f"wrote {config.out}/metrics.json and {config.out}/log.csv")
    return 0


if __name__ == "__main__":
    sys.exit(main())
