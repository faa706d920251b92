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
  # Kept out of the yaml so that dataset keys stay as they were: the ego's start drawn per episode,
  #   "+scenarios.circular.metadrive.spawn={speed: [0.0, 10.0], longitude: [5.0, 45.0]}"   (m/s; m along the
  #   50 m start block), so that the curve is met at speed with little straight left, as after a junction
  #   on urban (experts/README.md, "Session 25").
highway:
  # Entry straight -> one arc (radius = innermost lane centre, <= 25 m) -> exit straight, same-direction IDM traffic.
  lane_width: 3.5
  lanes: 2
  radius: [20.0, 25.0]          # m, sampled per seed
  angle: [90.0, 135.0]          # degrees, sampled per seed
  directions: [left, right]     # bend direction, drawn per seed
  entry_length: 30.0
  exit_length: 40.0             # the destination is the end of the exit road
  ego_start: [5.0, 12.0]        # m along the entry road
  ego_speed: [0.0, 5.0]
  npc_speed: [6.0, 10.0]
  speed_limit: 15.0
  slot_length: 8.0
  max_vehicles: 24
  v_max: 22.22
  arrive_margin: 5.0
