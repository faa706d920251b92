# Urban mix for case generalization (paper §IV-C): every seed builds a route of `num_blocks`
# blocks drawn from intersections, curves and roundabouts, with denser traffic.
kind: urban
traffic_density: 0.25
horizon: 1500
train_seeds: {start: 0, num: 5000}
eval_seeds: {start: 100000, num: 500}
reward: {c1: 1.0, c2: 0.1, success_reward: 10.0, crash_penalty: 5.0, out_of_road_penalty: 5.0}
metadrive:
  num_blocks: 3
  destination: null
  lane_num: 2
  curve_radius: [20.0, 40.0]
  curve_angle: [45.0, 135.0]
  # Options left out here so that dataset keys stay as they were (add them with `+`):
  #   +scenarios.urban.metadrive.map=XCO                 the paper's form: intersection, curve, roundabout
  #   "+scenarios.urban.metadrive.segment_handover={circular: 40.0}"   hand a block to the next expert early
  #   +scenarios.urban.metadrive.block_local_navigation=true           the state's route ends at the current
  #       block's exit, as on the one-block maps the experts learnt (experts/README.md, "Session 25")
highway:
  # Every scenario seed draws one layout; each layout uses the backend defaults (the values written out
  # in conf/scenarios/<layout>.yaml) merged with the overrides below, and this scenario's traffic_density.
  layouts: [intersection, circular, roundabout]
  intersection: {}
  circular: {radius: [20.0, 40.0], angle: [45.0, 135.0]}
  roundabout: {}
