# @package _global_
# The authors' evaluation protocol (their released evaluation script): one fixed map per scenario
# (MetaDrive num_scenarios=1, start_seed=5), random traffic in every episode, traffic_density 0.2,
# horizon 1000, use_lateral_reward=True; success is still arrive_dest. Here the episode's seed (from
# train_seeds / eval_seeds, still disjoint) draws the traffic on the one map, so episodes are
# reproducible. On highway-env the analogue: every episode on the layout of seed 5, traffic drawn
# per episode. `python train.py +experiment=scenario_adaptation protocol=paper -m seed=0,1,2`
protocol:
  name: paper
  suffix: "-paper"
scenarios:
  intersection: {map_seed: 5, traffic_density: 0.2, horizon: 1000, reward: {lateral: true}}
  circular: {map_seed: 5, traffic_density: 0.2, horizon: 1000, reward: {lateral: true}}
  roundabout: {map_seed: 5, traffic_density: 0.2, horizon: 1000, reward: {lateral: true}}
  # Case generalization's urban (paper §IV-C: "the experimental environment simulates urban traffic";
  # Fig. 4a shows the three typical scenarios on one road): on MetaDrive the paper's block form,
  # intersection -> curve -> roundabout (map XCO), on the one map of seed 5, with the others' traffic
  # and horizon. On highway-env the analogue is the layout of seed 5 (one of urban's three layouts).
  urban: {map_seed: 5, traffic_density: 0.2, horizon: 1000, reward: {lateral: true}, metadrive: {map: XCO}}
# The shipped experts' eval.json files quote the held-out protocol: an evaluation under this one
# writes eval-paper.json beside the policy (what the imitation ceiling under this protocol sets its
# clones against), and expert_select does not ship over the held-out experts.
expert_select: {ship: false}
