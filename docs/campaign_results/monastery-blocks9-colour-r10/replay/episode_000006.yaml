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
start: [48.49466935787513, -6.850832662266684, 0.9799962556219469, -1.1937050208544722]
duration: 8.0
headless: true
realtime_rate: 1.0
seed: 6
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
- start: 5.598405063473479
  command: [0.8344909000504283, 0.15874866156454362, -0.22585466529638173]
- start: 7.974613348796143
  command: [0.6942082962586911, -0.1933371621625354, 0.26875717192115534]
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
