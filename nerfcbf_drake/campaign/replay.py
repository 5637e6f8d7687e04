"""Meshcat HTML replays of campaign episodes: rerun one with Meshcat recording, save the page.

The episode reruns from its own config (the same as its row's), with Meshcat views on and no
real-time pacing; `MeshcatVisualizer`'s recording of the room and the robot body is published
as an animation and written as one self-contained HTML file (open it in a browser, no server).
Meshcat listens on localhost only while the episode runs.
"""

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Any, Dict

from nerfcbf_drake.campaign.generator import teleop_config
from nerfcbf_drake.outputs import PathLike, write_text_atomic

if TYPE_CHECKING:
    from nerfcbf_drake.campaign.config import CampaignConfig
    from nerfcbf_drake.campaign.generator import EpisodeSpec


def write_html_replay(
    config: "CampaignConfig", spec: "EpisodeSpec", path: PathLike
) -> Dict[str, Any]:
    """Reruns episode `spec` of campaign `config` and writes its Meshcat replay to `path`.

    Returns the rerun's metrics dict.
    """
    from pydrake.geometry import Meshcat, MeshcatParams

    from nerfcbf_drake.sim.episode import run_episode

    params = MeshcatParams()
    params.host = "localhost"
    meshcat = Meshcat(params)
    run = dataclasses.replace(teleop_config(config, spec), headless=False, realtime_rate=0.0)

    def start_recording(systems):
        systems.visualizer.visualizer.StartRecording(set_transforms_while_recording=False)

    metrics, systems = run_episode(run, meshcat, start_recording)
    assert systems.visualizer is not None  # Not headless: the Meshcat views exist.
    visualizer = systems.visualizer.visualizer
    visualizer.StopRecording()
    visualizer.PublishRecording()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, meshcat.StaticHtml())
    return metrics
