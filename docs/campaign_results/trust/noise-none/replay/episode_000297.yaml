dynamics: single
policy: velocity-script
predictor: nerf
map: ''
scan_radius: 0.0
mapping: 'off'
controller: visual-cbf
rig: ring4-tall
scene: ''
scene_up: z
start: [-0.16263354706548092, -2.337119892604871, -0.408, -1.8032114907745678]
duration: 5.0
headless: true
realtime_rate: 1.0
seed: 297
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [-0.09479444648020637, -0.3438647934713039, -0.046525706460182364]
- start: 1.1948184892511842
  command: [-0.07110616506012699, 0.531989447199769, 0.061826866881904086]
- start: 2.872608188475757
  command: [-0.1339930677843363, 0.7938812547946019, 0.06028638510747941]
- start: 4.19217018067631
  command: [-0.25853061354690055, 0.7141918052429334, 0.1556685946433773]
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
