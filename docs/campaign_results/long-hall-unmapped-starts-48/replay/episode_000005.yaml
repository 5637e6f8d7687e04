dynamics: dubins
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
start: [53.06955208191678, 0.9788484392660594, 1.0, -1.3226169507077419]
duration: 20.0
headless: true
realtime_rate: 1.0
seed: 5
out: ''
allow_unsafe_start: false
forward_magnitude: 1.0
script:
- start: 0.0
  command: [-0.22314074742049608, -0.36584154918062645, -0.6215427345896529]
- start: 1.1612358887277046
  command: [0.32291486605668285, 0.45132566298579163, 0.6231718192870852]
- start: 3.5744671286811593
  command: [0.18383539398318208, -0.38984138854030453, -0.23745881254917656]
- start: 4.775746063967099
  command: [-0.16321928138848749, -0.5370071430210869, 0.6197507590994831]
- start: 6.154188135418068
  command: [0.5724511375172157, 0.10377256450761776, 0.7853791325311823]
- start: 8.59827279948861
  command: [0.3417640251991228, 0.6533217631841947, -0.6063215990372346]
- start: 9.90293893810157
  command: [-0.3570637563368233, -0.8634051974846045, -0.7005816296027275]
- start: 11.091299393059533
  command: [-0.48986977565360634, -0.1138371645606233, -0.3129861143562236]
- start: 13.561212260023112
  command: [0.7017195302486857, -0.32789192325337146, -0.021845800824613848]
- start: 15.069104521258456
  command: [0.33158413200199066, 0.46311243921319745, -0.6029892517464529]
- start: 17.241905642864282
  command: [0.485472919040557, 0.7022625512206537, 0.16034720498518862]
- start: 19.547945312096353
  command: [0.5792499834216811, 0.466526288323865, -0.029595938209746486]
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
