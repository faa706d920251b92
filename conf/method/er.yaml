# Experience replay from the reservoir of earlier tasks (conf/replay).
defaults:
  # The network this method trains (`policy=<name>` on the command line replaces it).
  - override /policy@_global_.policy: mlp
  - _self_

_target_: mope.cl_baselines.make_method
name: er
# Imitation loss: mse (eq. 5) | kl (needs action_loc / action_scale in the data).
imitation: mse
# Batch key of the expert action (the mse target).
target_key: action
# kl only: action_loc / action_scale are the expert's Gaussian before its tanh (as the datasets store it).
expert_pre_tanh: true
# Share of every batch drawn from the history: the shared replay.history_share (null: the union, uniformly).
history_ratio: ${replay.history_share}
seed: ${seed}
