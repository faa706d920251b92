# Busy multi-lane roundabout (paper §IV-A).
kind: roundabout
traffic_density: 0.2
horizon: 1000
train_seeds: {start: 0, num: 5000}
eval_seeds: {start: 100000, num: 500}
reward: {c1: 1.0, c2: 0.1, success_reward: 10.0, crash_penalty: 5.0, out_of_road_penalty: 5.0}
metadrive:
  map: O
  destination: null
  lane_num: 2
highway: {}
