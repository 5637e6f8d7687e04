dynamics: single
policy: velocity-script
predictor: nerf
map: ''
scan_radius: 0.0
mapping: inline
map_window: true
map_storage: dense
controller: visual-cbf
rig: ring4-tall
scene: /work/campaigns/scenes/long_hall/long_hall.obj
scene_up: z
start: [29.6918093763391, 0.6423699083005766, 1.0, -3.0418806680398647]
duration: 20.0
headless: true
realtime_rate: 1.0
seed: 31
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [-0.46129120346693986, -0.42851112205460823, -0.014615683462403384]
- start: 2.417418378078122
  command: [0.8347479146443012, 0.14059594388880853, -0.3869856693303289]
- start: 4.76303356061511
  command: [-0.11904719038174229, -0.4675050162194016, 0.2025164022293131]
- start: 7.0517548556473715
  command: [-0.39029802219547677, 0.36409415165186576, 0.715494596220484]
- start: 8.276548304187965
  command: [0.2032518327368358, -0.29695330103946804, -0.37061279769387157]
- start: 9.345970969226578
  command: [0.5997708940010257, 0.5678935068324819, 0.15054156280066167]
- start: 10.913027201502077
  command: [-0.48654232604338293, -0.012777587957909259, -0.16995455482110755]
- start: 12.259287553345114
  command: [0.3728633529584496, 0.3776441229308479, 0.7579646897556687]
- start: 13.647396324291194
  command: [0.11390708151242832, 0.8317397936996886, -0.7133582325709805]
- start: 14.668048019460983
  command: [-0.8372958765938848, -0.4346422419749778, 0.19802552778305016]
- start: 16.591026694104713
  command: [-0.12213541081494192, 0.49171195237394894, 0.24328987349517162]
- start: 19.042783714188364
  command: [-0.2690560590523668, -0.5253309082017813, -0.10059910881413203]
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
