# High-curvature circular road: a curve of radius <= 25 m (paper §IV-A).
kind: circular
traffic_density: 0.1
horizon: 1000
train_seeds: {start: 0, num: 5000}
eval_seeds: {start: 100000, num: 500}
reward: {c1: 1.0, c2: 0.1, success_reward: 10.0, crash_penalty: 5.0, out_of_road_penalty: 5.0}
metadrive:
  map: C
  destination: null
  lane_num: 2
  # Curve radius and angle ranges (m, degrees) sampled per seed; MetaDrive's own are 25–60 m, 45–135°.
  curve_radius: [20.0, 25.0]
  curve_angle: [90.0, 135.0]
highway: {}
