dynamics: single
policy: velocity-script
predictor: nerf
map: /work/scratch/samurai_blocks9c.pt
scan_radius: 0.0
mapping: thread
map_window: true
map_storage: dense
controller: visual-cbf
rig: ring4-tall
scene: /root/.pyenv/versions/3.11.7/lib/python3.11/site-packages/pybullet_data/samurai.urdf
scene_up: z
start: [37.945901138801574, -2.860305963716445, 0.9799962556219469, -2.9710082649395666]
duration: 15.0
headless: true
realtime_rate: 1.0
seed: 9
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [0.9852399783126652, -0.17117881041314398, 0.0]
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
