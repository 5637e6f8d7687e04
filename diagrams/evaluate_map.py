"""Evaluates a map against ground truth and writes JSON
(`nerfcbf_drake.experiments.map_evaluation`).

    python -m diagrams.evaluate_map [--map FILE] [--scene PATH] [--views N] [--out FILE]
                                    [--tracking-seconds S] [--no-mapping] [--seed S]
                                    [--worst-case-seconds S] [--no-worst-case]

1. Held-out views: depth L1, hole fraction and min-depth error of the accelerated renderer
   against Drake's TRUE depth (never against the map's own renders), at the CBF resolution.
2. Tracking: a scripted run through the free space at 10 Hz; each frame is tracked from a
   motion-model guess (previous estimate composed with the commanded motion, plus odometry
   noise), with online mapping on keyframes; reports ATE RMSE against the true poses.
3. Timings: NSPredict for 1 / 10 / 100 candidates, tracking ms per frame, mapping ms per
   iteration.
4. Worst case: the paper's runs (forward at full magnitude into the wall the default start
   pose faces, single and double integrator, ground-truth foresight); the map's depth at the
   TRUE camera pose of every tick against Drake's true depth, per run and pooled, with the
   signed min-depth error (pred - true; positive = the map thinks the wall is farther).
"""

import json
import sys
from pathlib import Path

from nerfcbf_drake.assets import room1_map_path
from nerfcbf_drake.cache import check_writable
from nerfcbf_drake.errors import ArgumentParser, UserError, cli_main
from nerfcbf_drake.evaluation.metrics import json_safe, write_json
from nerfcbf_drake.experiments.map_evaluation import evaluate_map
from nerfcbf_drake.nerf.checkpoint import load_map
from nerfcbf_drake.options import Range, check_number
from nerfcbf_drake.outputs import full_disk_says
from nerfcbf_drake.scenes.scene import load_scene

DEFAULT_MAP = room1_map_path()


@cli_main
def main(argv=None):
    parser = ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--map", default=str(DEFAULT_MAP))
    parser.add_argument("--scene", default=None)
    parser.add_argument("--views", type=int, default=100, help="held-out views (>= 1)")
    parser.add_argument(
        "--tracking-seconds",
        type=float,
        default=60.0,
        help="length of the tracking run (0: no tracking section)",
    )
    parser.add_argument("--no-mapping", action="store_true")
    parser.add_argument(
        "--worst-case-seconds",
        type=float,
        default=10.0,
        help="length of each worst-case run (10 Hz ticks; 0: no worst-case section)",
    )
    parser.add_argument(
        "--no-worst-case",
        action="store_true",
        help="skip the worst-case section (two closed-loop runs)",
    )
    parser.add_argument("--seed", type=int, default=2024)
    parser.add_argument("--out", default="out/nerf_eval.json")
    args = parser.parse_args(argv)
    check_number("--views", args.views, Range.parse("[1, 100000]"), integer=True)
    check_number("--tracking-seconds", args.tracking_seconds, Range.parse("[0, 1e5]"))
    check_number("--worst-case-seconds", args.worst_case_seconds, Range.parse("[0, 1e5]"))
    check_number("--seed", args.seed, Range.parse("[0, 4294967296)"), integer=True)
    out = Path(args.out)
    if out.is_dir():
        raise UserError(f"--out {out} is a directory; name the JSON file (e.g. {out}/eval.json)")
    check_writable(out.parent, "output directory of --out")  # Before minutes of evaluation.
    scene = load_scene(args.scene)
    nerf_map = load_map(args.map, scene=scene)
    result = evaluate_map(
        nerf_map,
        scene,
        args.views,
        args.seed,
        0.0 if args.no_worst_case else args.worst_case_seconds,
        args.tracking_seconds,
        not args.no_mapping,
        map_name=args.map,
        progress=True,
    )
    print(json.dumps(json_safe(result), indent=1), flush=True)  # First: a full disk keeps it.
    with full_disk_says(out, "the results printed above on stdout"):
        write_json(out, result)  # Strict JSON (NaN as null), written atomically.


if __name__ == "__main__":
    sys.exit(main())
