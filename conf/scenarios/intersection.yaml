# Unprotected left turn against oncoming IDM traffic (paper §IV-A).
kind: intersection
traffic_density: 0.1
# Env steps (0.1 s each) before an episode times out.
horizon: 1000
# Disjoint seed ranges: training episodes draw from train_seeds, evaluation uses eval_seeds.
train_seeds: {start: 0, num: 5000}
eval_seeds: {start: 100000, num: 500}
# Eq. 4: R = c1·(d_t − d_{t−1}) + c2·v_t/v_max + R_t (R_t: +success_reward, −crash_penalty, −out_of_road_penalty).
reward: {c1: 1.0, c2: 0.1, success_reward: 10.0, crash_penalty: 5.0, out_of_road_penalty: 5.0}
metadrive:
  map: X
  # MetaDrive's X block exits: 1X0_1_ right, 1X1_1_ straight, 1X2_1_ left.
  destination: 1X2_1_
  lane_num: 2
highway: {}
