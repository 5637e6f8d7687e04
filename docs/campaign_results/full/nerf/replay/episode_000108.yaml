dynamics: single
policy: velocity-script
predictor: nerf
map: ''
scan_radius: 0.0
mapping: inline
controller: visual-cbf
rig: ring4-tall
scene: multiroom
scene_up: z
start: [1.4709106901480027, 3.9765205832811774, 1.0, 0.14209862920726968]
duration: 5.0
headless: true
realtime_rate: 1.0
seed: 108
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [-0.015806700323058823, 0.9636351904456049, -0.08170850183973846]
- start: 2.0713550628102775
  command: [0.2590482093333588, 0.7441626894073164, -0.029308698765596913]
- start: 3.207904683230724
  command: [0.04196528692902327, 0.3166100417941121, 0.19961948018981623]
- start: 4.5143479076130255
  command: [0.1080195529773984, -0.513807867220188, 0.09541502722958317]
cbf:
  d_c: 0.1
  alpha: 0.5
  beta: 1.0
  batch_size: 10
  max_batches: 5
  candidate_std: 1.0
  line_search_candidates: 5
  max_invalid_fraction: 0.5
  seed: 0
  step_budget_ms: 3600000.0
  robust_reference: true
limits:
  max_speed: 2.0
  max_acceleration: 3.0
  max_yaw_rate: 2.0
depth_noise:
  preset: none
  frame_drop: 0.0
  latency_ms: 0.0
  max_frame_age_s: 0.25
  near_margin_m: 0.05
boxes: []
