# MoPE (Algorithm 1): new column + gate output per task, old columns frozen, trained on W~_i.
defaults:
  # The network this method trains (`policy=<name>` on the command line replaces it).
  - override /policy@_global_.policy: mope
  - _self_

_target_: mope.cl_baselines.make_method
name: mope
# Imitation loss: mse (eq. 5) | kl (needs action_loc / action_scale in the data).
imitation: mse
# Batch key of the expert action (the mse target).
target_key: action
# kl only: action_loc / action_scale are the expert's Gaussian before its tanh (as the datasets store it).
expert_pre_tanh: true
# weighted (eq. 13: sum_m w_m ||h_m - y||^2) | mixed (authors' code: ||sum_m w_m h_m - y||^2)
loss: weighted
# Weight of the gate-entropy penalty (eqs. 16-17); > 0 makes the gate sparser.
entropy_weight: 0.0
history_ratio: null
# Eq. 14: least-squares step on the new expert's output layer at the end of each task.
least_squares: false
least_squares_samples: 4096
ridge: 1.0e-3
# Algorithm 1's tolerance Gamma on the output difference (null: off), and the extra-step cap.
tolerance: null
tolerance_max_steps: 0
tolerance_check_every: 100
seed: ${seed}
