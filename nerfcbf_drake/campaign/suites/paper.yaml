# The paper's Section V experiments (diagrams.paper_experiments) on the campaign engine: each
# closed-loop setting of nerfcbf_drake/experiments/paper.py (run_settings) as a campaign part
# of 50 perturbed starts of the paper's manoeuvre (family `paper`: Room1's start 2.5 m from
# the wall facing it, moved within +-0.1 m and +-5 deg, straight ahead at 1 m/s or 1 m/s^2
# for 10 s through the front camera), ground-truth foresight.
#   python -m diagrams.campaign --suite paper --out out/paper_suite
# NeRF-Navigation runs at the paper experiments' 500/50 Adam iterations (1/5 of the
# published); the density CBF's last part is the margin d_c of experiments.paper.density_margin.
# The filter's wall-clock step budget (CbfConfig.step_budget_ms, 2 s, a real-time guard that
# brakes a step running longer) is lifted to an hour: on a loaded machine it fired from load
# alone, so a part's rows depended on the machine, not only on the seed (docs/experiments.md).
# Every part selects the paper's candidate search (CbfConfig.search: paper; the default,
# boundary, is the deterministic warm-started search of docs/safety_filter.md).
description: >-
  The paper's experiments (diagrams.paper_experiments' settings) as campaigns of 50 perturbed
  starts each: family `paper` (Room1's paper start moved uniformly within 0.1 m in x and y and
  5 deg in yaw, straight at the wall for 10 s, front camera), ground-truth foresight, seed 0.
parts:
  - name: si-cbf
    description: visual CBF, single integrator
    dynamics: [single]
    controller: visual-cbf
    scenes: [room1]
    episodes: 50
    predictors: [ground-truth]
    families: [paper]
    episode_seconds: 10.0
    seed: 0
    timeout_s: 1800.0
    run:
      rig: front
      forward_magnitude: 1.0
      cbf: {search: paper, d_c: 0.1, alpha: 0.5, step_budget_ms: 3.6e6}
  - name: di-cbf
    description: visual CBF, double integrator
    dynamics: [double]
    controller: visual-cbf
    scenes: [room1]
    episodes: 50
    predictors: [ground-truth]
    families: [paper]
    episode_seconds: 10.0
    seed: 0
    timeout_s: 1800.0
    run:
      rig: front
      forward_magnitude: 1.0
      cbf: {search: paper, d_c: 0.1, alpha: 0.5, beta: 1.0, step_budget_ms: 3.6e6}
  - name: nav-si
    description: NeRF-Navigation, single integrator
    dynamics: [single]
    controller: nerf-navigation
    scenes: [room1]
    episodes: 50
    predictors: [ground-truth]
    families: [paper]
    episode_seconds: 10.0
    seed: 0
    timeout_s: 1800.0
    nerf_nav: {first_iterations: 500, replan_iterations: 50}
    run:
      rig: front
      forward_magnitude: 1.0
      cbf: {search: paper, step_budget_ms: 3.6e6}
  - name: nav-di
    description: NeRF-Navigation, double integrator
    dynamics: [double]
    controller: nerf-navigation
    scenes: [room1]
    episodes: 50
    predictors: [ground-truth]
    families: [paper]
    episode_seconds: 10.0
    seed: 0
    timeout_s: 1800.0
    nerf_nav: {first_iterations: 500, replan_iterations: 50}
    run:
      rig: front
      forward_magnitude: 1.0
      cbf: {search: paper, step_budget_ms: 3.6e6}
  - name: density-cbf-20
    description: density CBF, d_c = -20.0 /m (paper)
    dynamics: [single]
    controller: density-cbf
    scenes: [room1]
    episodes: 50
    predictors: [ground-truth]
    families: [paper]
    episode_seconds: 10.0
    seed: 0
    timeout_s: 1800.0
    run:
      rig: front
      forward_magnitude: 1.0
      cbf: {search: paper, d_c: -20.0, alpha: 0.5, step_budget_ms: 3.6e6}
  - name: density-cbf-30
    description: density CBF, d_c = -30.0 /m (paper)
    dynamics: [single]
    controller: density-cbf
    scenes: [room1]
    episodes: 50
    predictors: [ground-truth]
    families: [paper]
    episode_seconds: 10.0
    seed: 0
    timeout_s: 1800.0
    run:
      rig: front
      forward_magnitude: 1.0
      cbf: {search: paper, d_c: -30.0, alpha: 0.5, step_budget_ms: 3.6e6}
  - name: density-cbf-40
    description: density CBF, d_c = -40.0 /m (paper)
    dynamics: [single]
    controller: density-cbf
    scenes: [room1]
    episodes: 50
    predictors: [ground-truth]
    families: [paper]
    episode_seconds: 10.0
    seed: 0
    timeout_s: 1800.0
    run:
      rig: front
      forward_magnitude: 1.0
      cbf: {search: paper, d_c: -40.0, alpha: 0.5, step_budget_ms: 3.6e6}
  - name: density-cbf-margin
    description: density CBF, d_c = density 1.5 cm beyond the body (ours)
    dynamics: [single]
    controller: density-cbf
    scenes: [room1]
    episodes: 50
    predictors: [ground-truth]
    families: [paper]
    episode_seconds: 10.0
    seed: 0
    timeout_s: 1800.0
    run:
      rig: front
      forward_magnitude: 1.0
      cbf: {search: paper, d_c: -1.2976721549170142e-07, alpha: 0.5, step_budget_ms: 3.6e6}
  - name: sweep-dc-0.5
    description: d_c sweep, d_c = 0.5 m
    dynamics: [single]
    controller: visual-cbf
    scenes: [room1]
    episodes: 50
    predictors: [ground-truth]
    families: [paper]
    episode_seconds: 10.0
    seed: 0
    timeout_s: 1800.0
    run:
      rig: front
      forward_magnitude: 1.0
      cbf: {search: paper, d_c: 0.5, alpha: 0.5, step_budget_ms: 3.6e6}
  - name: sweep-dc-0.9
    description: d_c sweep, d_c = 0.9 m
    dynamics: [single]
    controller: visual-cbf
    scenes: [room1]
    episodes: 50
    predictors: [ground-truth]
    families: [paper]
    episode_seconds: 10.0
    seed: 0
    timeout_s: 1800.0
    run:
      rig: front
      forward_magnitude: 1.0
      cbf: {search: paper, d_c: 0.9, alpha: 0.5, step_budget_ms: 3.6e6}
  - name: sweep-alpha-0.25
    description: alpha sweep, alpha = 0.25
    dynamics: [single]
    controller: visual-cbf
    scenes: [room1]
    episodes: 50
    predictors: [ground-truth]
    families: [paper]
    episode_seconds: 10.0
    seed: 0
    timeout_s: 1800.0
    run:
      rig: front
      forward_magnitude: 1.0
      cbf: {search: paper, d_c: 0.1, alpha: 0.25, step_budget_ms: 3.6e6}
  - name: sweep-alpha-0.75
    description: alpha sweep, alpha = 0.75
    dynamics: [single]
    controller: visual-cbf
    scenes: [room1]
    episodes: 50
    predictors: [ground-truth]
    families: [paper]
    episode_seconds: 10.0
    seed: 0
    timeout_s: 1800.0
    run:
      rig: front
      forward_magnitude: 1.0
      cbf: {search: paper, d_c: 0.1, alpha: 0.75, step_budget_ms: 3.6e6}
