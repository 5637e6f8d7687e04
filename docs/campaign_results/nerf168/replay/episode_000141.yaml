dynamics: dubins
policy: velocity-script
predictor: nerf
map: ''
scan_radius: 0.0
mapping: inline
controller: visual-cbf
rig: ring4-tall
scene: corridor_poles
scene_up: z
start: [13.439222070395752, 0.04647599096916849, 1.0, -1.6082727259200331]
duration: 5.0
headless: true
realtime_rate: 1.0
seed: 141
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [0.49170213508658306, 0.4592425337928827, 0.27119523046967564]
- start: 1.2495165092639824
  command: [0.2603919254074666, -0.3207752294947992, 0.0022806219149439366]
- start: 3.5584265332147504
  command: [0.8900580376652116, -0.19017700921133185, -0.5994994117452439]
- start: 4.929276919599131
  command: [0.2754040133727313, -0.26103395759450015, -0.6059286218238205]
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
