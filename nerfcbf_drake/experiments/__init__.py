"""The paper's Section V experiments on top of the campaign engine: figures, runtime table and
REPORT.md.

`paper.run_all(out_dir, quick, predictor, seed)` runs the paper suite (`plan.paper_suite`:
every closed-loop setting as a campaign part, each with the chosen predictor for "ours" and
ground-truth foresight as the reference row) through `campaign.suite.run_suite`, which plans,
runs (in this process or on Ray) and stores the episodes, then reads the parts' rows and logs
back and makes what is paper-specific:

  1. single integrator, visual CBF (d_c = 0.1, alpha = 0.5), N runs: h, intervention and true
     distance over time (Fig. 4a), a render strip every 0.5 s with the CBF bar (Fig. 3), video;
  2. double integrator, beta = 1: h, intervention, speed, true distance (Fig. 5a);
  3. NeRF-Navigation for both plants (Fig. 4b, 5b) with its time per step;
  4. a runtime table (filter with a safe nominal, a 10-candidate batch, NeRF-Navigation);
     micro-benchmarks outside the diagram, not episodes;
  5. sweeps of d_c at alpha = 0.5 and of alpha at d_c = 0.1 (Fig. 6);
  6. the density-CBF ablation and density slices (Fig. 7);
and writes `REPORT.md` setting each measured number beside the paper's claim. Every safety
number comes from ground truth (the true depth image's minimum and the true Euclidean clearance
of the body sphere to the room mesh), never from a map.

Modules:
  * `plan`: the `Plan` (how much to run) and `paper_suite`, the settings as campaign parts;
  * `runs`: a part's runs read back from its campaign (rows, logs), per-run metrics and
    across-run statistics;
  * `runtime`: step times of the filter and NeRF-Navigation outside the loop;
  * `figures`: the figures and the video;
  * `report`: REPORT.md, one function per section;
  * `paper`: `run_all`, which runs the suite and composes the rest;
  * `map_evaluation`: the NeRF map against the truth along the worst-case paths
    (`diagrams.evaluate_map`), a map experiment apart from the paper's.
"""
