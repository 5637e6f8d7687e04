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
start: [46.59994730357988, -1.9131526055762853, 0.9799962556219469, -2.145770139901069]
duration: 8.0
headless: true
realtime_rate: 1.0
seed: 12
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [0.40904565247932295, 0.12713630884935614, -0.2315172007944587]
- start: 1.3648021530615746
  command: [0.588993765914327, -0.0012850990311877736, -0.35207777579559213]
- start: 2.990071044323739
  command: [0.6167532174422521, -0.05812338189744818, -0.11627225422407872]
- start: 5.128945251446619
  command: [0.6429282815284626, 0.020831496813864942, -0.07890342956566504]
- start: 7.536249990506539
  command: [0.8840143586666398, -0.0513013486193865, -0.08361339148645042]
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
