# A 1-D "drive to the target" task with a known optimal return (mope/envs/toy.py), for tests and
# quick checks of the learners. The scenario is ignored; every scenario name maps onto this task.
backend: toy
obs_dim: 4
horizon: 10
max_move: 0.5
tolerance: 0.05
road_half_width: 1.5
start_range: 1.0
success_reward: 1.0
out_of_road_penalty: 1.0
