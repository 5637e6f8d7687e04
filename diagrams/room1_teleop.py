"""Drive a robot through Room1 with a vision-based safety filter between you and the robot.

    python -m diagrams.room1_teleop                 # interactive: open the printed Meshcat URL
    python -m diagrams.room1_teleop --headless --policy forward --duration 10 --out out/run
    python -m diagrams.room1_teleop --headless --policy forward --duration 10 --record run.mcap

Interactive mode runs in real time until stopped (Ctrl-C). Keys in the Meshcat page: arrows or
W/S to drive, A/D to strafe, Left/Right to turn, Space to stop. `--config FILE` reads a YAML
`TeleopConfig` (see nerfcbf_drake/config.py); flags given on the command line override it.
`--record run.mcap` records each tick as ROS 2 messages in an MCAP file (docs/ros2.md), also
when the run is stopped early.

Bad input (a config value, file, start pose or --out) prints one line `error: ...` and exits
with status 2 before anything is built. However a run ends (its duration, Ctrl-C, SIGTERM, an
error), the steps simulated are written to --out, and metrics.json's `status` says which; the
exit status too: 0 completed, 130 Ctrl-C, 143 SIGTERM, 1 a fault (a full disk: one line
naming what was kept).
"""

import argparse
import ipaddress
import json
import logging
import sys
from typing import TYPE_CHECKING, List, Optional, Tuple

from nerfcbf_drake.config import TeleopConfig, load_config
from nerfcbf_drake.errors import ArgumentParser, cli_main, interrupt_exit_code, interrupt_signal
from nerfcbf_drake.evaluation.metrics import json_safe
from nerfcbf_drake.options import FlagBinding, add_flags, apply_flags
from nerfcbf_drake.sim.episode import EpisodeInterrupted, run_episode

if TYPE_CHECKING:
    from pydrake.geometry import Meshcat

log = logging.getLogger("nerfcbf_drake.teleop")


def make_parser() -> Tuple[argparse.ArgumentParser, List[FlagBinding]]:
    """The command line: --config, then every flagged `TeleopConfig` option (options.py)."""
    p = ArgumentParser(
        description=__doc__.split("\n")[1], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--config", help="YAML file with a TeleopConfig")
    return p, add_flags(p, TeleopConfig)


def parse_args(argv: Optional[List[str]] = None) -> argparse.Namespace:
    return make_parser()[0].parse_args(argv)


def config_from_args(args: argparse.Namespace) -> TeleopConfig:
    """The config file's `TeleopConfig` (or the defaults) with the flags given, validated."""
    return apply_flags(args, load_config(args.config), make_parser()[1]).validate()


def is_loopback(host: str) -> bool:
    """True for an interface only this machine reaches (localhost, 127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # A host name, or "*" (every interface).
        return False


def start_meshcat(host: str) -> "Meshcat":
    """Meshcat listening on `host` only; any other than loopback is logged as a warning."""
    from pydrake.geometry import Meshcat, MeshcatParams

    params = MeshcatParams()
    params.host = host
    meshcat = Meshcat(params)
    if not is_loopback(host):
        log.warning(
            "Meshcat listens on %s (port %d): anyone who can reach this machine there can "
            "open the page and drive the robot",
            "every interface" if host in ("*", "0.0.0.0", "::") else host,
            meshcat.port(),
        )
    return meshcat


@cli_main
def main(argv=None):
    """Exit status 0 (completed), 1 (a fault: a full disk, or a bug with its traceback), 2 (a
    user error: one line on stderr), 130 (Ctrl-C) or 143 (SIGTERM), after the outputs of the
    steps simulated so far were written (`errors.cli_main`)."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    config = config_from_args(parse_args(argv))
    recording = None
    if config.record:  # Checked before anything is built.
        from nerfcbf_drake.ros2.record import TeleopRecording

        recording = TeleopRecording(config.record, config)
    meshcat = None
    if not config.headless:
        meshcat = start_meshcat(config.meshcat_host)
        print(f"Meshcat is at {meshcat.web_url()} (open it in a browser)", flush=True)
    try:
        metrics, _ = run_episode(
            config, meshcat, watchers=[recording.add_to] if recording is not None else []
        )
    except EpisodeInterrupted as e:  # Ctrl-C or SIGTERM once the simulation ran.
        print_summary(config, e.metrics)
        return e.exit_code
    except KeyboardInterrupt as e:  # Before the simulation (e.g. during a map build).
        print(
            f"stopped by {interrupt_signal(e)} before the run's outputs were written",
            file=sys.stderr,
        )
        return interrupt_exit_code(e)
    finally:
        if recording is not None:
            recording.close()
    print_summary(config, metrics)
    if recording is not None and recording.recorder is not None:
        print(f"recorded {recording.recorder.messages} messages in {config.record}", flush=True)
    return 0


def print_summary(config, metrics):
    summary = {
        k: metrics[k]
        for k in (
            "status",
            "interrupted_by",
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
    print(json.dumps(json_safe(summary), indent=2), flush=True)
    if config.out:
        print(f"wrote {config.out}/metrics.json and {config.out}/log.csv", flush=True)


if __name__ == "__main__":
    sys.exit(main())
