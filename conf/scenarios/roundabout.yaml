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
highway:
  # Multi-lane ring with 4 single-lane arms (tangent entry / exit arcs); ego enters from the south.
  lane_width: 4.0
  lanes: 2
  radius: [20.0, 20.0]          # m, inner ring lane centre, sampled per seed
  entry_radius: 15.0            # m, entry / exit arcs
  access_length: 60.0
  exit_length: 40.0
  exit: 2                       # 1: first exit (east), 2: second (north), 3: third (west)
  ego_start: [5.0, 15.0]        # m along the south approach
  ego_speed: [0.0, 5.0]
  npc_speed: [6.0, 9.0]
  speed_limit: 15.0
  slot_length: 8.0              # slots on the ring and on the other three approaches
  max_vehicles: 24
  v_max: 22.22
  arrive_margin: 5.0
  # Not written out, so that the datasets keep their keys: npc_yield (default false). Add
  # +scenarios.roundabout.highway.npc_yield=true to make IDM traffic entering the ring yield to ring
  # traffic, the ego included (highway-env's RegulatedRoad with right of way for the ring lanes).
