dynamics: single
policy: velocity-script
predictor: nerf
map: ''
scan_radius: 0.0
mapping: inline
controller: visual-cbf
rig: ring4-tall
scene: office
scene_up: z
start: [3.3930207218387474, 2.666068741116876, 0.5, -1.1506107690389846]
duration: 5.0
headless: true
realtime_rate: 1.0
seed: 63
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [0.7647079054224755, -0.1632686418268329, -0.1437741849239328]
- start: 2.0843534414587257
  command: [0.3728231354396708, -0.1830848723811825, 0.3266109473873967]
- start: 3.8964622435180676
  command: [0.4487863586480246, 0.05256532826783646, 0.31552306192084656]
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
