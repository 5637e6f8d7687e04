"""Builds the Room1 stand-in assets: `python -m diagrams.build_room1_scene [--out DIR]`.

Writes room1.obj, room1.mtl, room1_atlas.png and scene.json (default: models/room1/, the
copy the repository ships and `nerfcbf_drake.scenes.scene.load_scene()` loads) and prints a summary.
"""

import json
import sys
from pathlib import Path

from diagrams.room1_generator import build_room1, room1_files
from nerfcbf_drake.errors import ArgumentParser, cli_main
from nerfcbf_drake.scenes.scene import DEFAULT_SCENE_PATH, load_scene


@cli_main
def main(argv=None):
    parser = ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out",
        type=Path,
        default=DEFAULT_SCENE_PATH.parent,
        help="output directory (default: %(default)s)",
    )
    args = parser.parse_args(argv)
    obj = build_room1(args.out)
    scene = load_scene(obj)
    lo, hi = scene.bounds
    print(f"wrote {obj.parent}")
    for name, path in room1_files(args.out).items():
        print(f"  {name:18s} {path.stat().st_size / 1e6:7.3f} MB")
    print(f"  triangles          {len(scene.triangles)}")
    print(f"  bounds             {lo.round(4).tolist()} .. {hi.round(4).tolist()} m")
    print(f"  start pose         {json.dumps(scene.start_pose.round(4).tolist())} (x, y, z, yaw)")


if __name__ == "__main__":
    sys.exit(main())
