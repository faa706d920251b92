# OWL: per-task heads, EWC on the shared trunk, an exponential-weights bandit over heads at test
# time driven by episode returns (no task label).
defaults:
  # The network this method trains (`policy=<name>` on the command line replaces it).
  - override /policy@_global_.policy: owl
  - _self_

_target_: mope.cl_baselines.make_method
name: owl
# Imitation loss: mse (eq. 5) | kl (needs action_loc / action_scale in the data).
imitation: mse
# Batch key of the expert action (the mse target).
target_key: action
# kl only: action_loc / action_scale are the expert's Gaussian before its tanh (as the datasets store it).
expert_pre_tanh: true
ewc_lambda: 100.0
fisher_samples: 1024
sigma: 1.0
mode: separate
gamma: 1.0
bandit_lr: 1.0
bandit_decay: 0.9
bandit_epsilon: 0.1
bandit_window: 5
# bandit (OWL: no task label at test time) | oracle (a reference row: each scenario's own head;
# run it as `method=owl method.head_selection=oracle` beside the bandit row).
head_selection: bandit
seed: ${seed}
