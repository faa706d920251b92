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
  # false (since session 16): the destination is the ego's alone; traffic keeps MetaDrive's own routes, so the
  # oncoming stream goes straight across the left turn. true: every traffic vehicle that can also drives to
  # 1X2_1_ (the oncoming stream turns into the ego's exit; no straight-through conflict), as every MetaDrive
  # intersection result before session 16 was measured (add scenarios.intersection.metadrive.traffic_follows_ego_destination=true).
  traffic_follows_ego_destination: false
  lane_num: 2
highway:
  # mope's own 4-arm junction (highway-env lanes, plain Road: no RegulatedRoad), one lane per direction.
  # The ego comes from the south and must turn left (west exit) across the oncoming IDM stream from the north.
  lane_width: 3.5
  access_length: 100.0          # m, approach roads (oncoming traffic spawns along the north one)
  exit_length: 40.0             # m, exit roads; the destination is the end of the west exit
  ego_start: [40.0, 60.0]       # m along the south approach, sampled per seed (junction at 100 m)
  ego_speed: [0.0, 5.0]         # m/s
  npc_turns: [straight, straight, left]   # oncoming routes, drawn uniformly per vehicle
  npc_speed: [6.0, 10.0]        # m/s, IDM initial / target speed
  speed_limit: 15.0             # m/s
  turn_speed_limit: 8.0         # m/s inside the junction
  slot_length: 6.0              # m; every slot holds an IDM vehicle with probability traffic_density
  max_vehicles: 24
  v_max: 22.22                  # m/s (80 km/h): speed normaliser of obs and of eq. 4's speed term
  arrive_margin: 5.0            # m before the end of the route counts as arrived
