dynamics: single
policy: velocity-script
predictor: ground-truth
map: ''
scan_radius: 0.0
mapping: inline
controller: visual-cbf
rig: ring4-tall
scene: room1
scene_up: z
start: [-2.3690756421181627, -0.878643916602518, -0.408, -1.1937050208544722]
duration: 5.0
headless: true
realtime_rate: 1.0
seed: 84
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [0.49381884344876953, -0.14771214395320764, -0.3327291153043212]
- start: 1.518477911116187
  command: [0.46927376991403186, -0.18836852552559838, 0.11288376648313603]
- start: 3.282776844858653
  command: [0.5394254520780621, -0.14363977177811021, -0.35323725135892686]
- start: 4.348943575095659
  command: [0.5782809888290005, -0.04775398368732723, 0.23531329599283868]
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
