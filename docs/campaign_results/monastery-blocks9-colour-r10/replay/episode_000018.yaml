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
start: [47.095901138801054, -5.760305963716281, 0.9799962556219469, -2.9710082649395666]
duration: 8.0
headless: true
realtime_rate: 1.0
seed: 18
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [0.8988241551772851, -0.07593517037197535, -0.2548611246053192]
- start: 1.9543644914956069
  command: [0.40743798857475616, -0.02655543676530616, 0.10134310627518972]
- start: 3.073382652246768
  command: [0.6269556863324345, 0.027229867974799624, -0.27221945491639055]
- start: 4.468361667452175
  command: [0.8188515918463385, 0.334224807360378, 0.1814066948000791]
- start: 5.653282222149939
  command: [0.8424949500108068, 0.35753258972804375, -0.1454975825206472]
- start: 7.1022157337121765
  command: [0.7850297767628089, -0.2804016220101555, 0.14853085220805773]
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
