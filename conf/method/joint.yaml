# Joint training on every task's data so far (upper bound).
defaults:
  # The network this method trains (`policy=<name>` on the command line replaces it).
  - override /policy@_global_.policy: mlp
  - _self_

_target_: mope.cl_baselines.make_method
name: joint
# Imitation loss: mse (eq. 5) | kl (needs action_loc / action_scale in the data).
imitation: mse
# Batch key of the expert action (the mse target).
target_key: action
# kl only: action_loc / action_scale are the expert's Gaussian before its tanh (as the datasets store it).
expert_pre_tanh: true
seed: ${seed}
# Re-initialise the policy before every task (joint BC from scratch on the union so far: the
# imitation ceiling); false continues from the previous task's weights.
from_scratch: false
