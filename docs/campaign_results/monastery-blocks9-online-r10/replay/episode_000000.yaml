dynamics: single
policy: velocity-script
predictor: nerf
map: /work/scratch/samurai_blocks9b.pt
scan_radius: 0.0
mapping: thread
map_window: true
map_storage: dense
controller: visual-cbf
rig: ring4-tall
scene: /root/.pyenv/versions/3.11.7/lib/python3.11/site-packages/pybullet_data/samurai.urdf
scene_up: z
start: [53.27423433568121, 2.5908599305320985, 0.9799962556219469, -3.03774645687452]
duration: 8.0
headless: true
realtime_rate: 1.0
seed: 0
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [0.8888563427967384, 0.3025258481748753, 0.08530862061374389]
- start: 2.0942448414759975
  command: [0.9535547836181809, 0.043592512162401446, 0.2526828432972258]
- start: 3.09835259173122
  command: [0.30111450875000456, 0.11827387612719871, 0.1837243571439553]
- start: 4.3618360226350585
  command: [0.6305038631290294, 0.25206529921921017, -0.16023048757009217]
- start: 5.995866854431546
  command: [0.34074060835625913, -0.18347620289122543, 0.13649953175490426]
- start: 7.966651121792921
  command: [0.5644287056607373, 0.06853435037907817, 0.3977679486313689]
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
