# Elastic weight consolidation: loss_ewc = lambda/2 sum_k F_k (theta - theta*_k)^2.
defaults:
  # The network this method trains (`policy=<name>` on the command line replaces it).
  - override /policy@_global_.policy: mlp
  - _self_

_target_: mope.cl_baselines.make_method
name: ewc
# Imitation loss: mse (eq. 5) | kl (needs action_loc / action_scale in the data).
imitation: mse
# Batch key of the expert action (the mse target).
target_key: action
# kl only: action_loc / action_scale are the expert's Gaussian before its tanh (as the datasets store it).
expert_pre_tanh: true
ewc_lambda: 100.0
# States of each finished task the diagonal Fisher averages over.
fisher_samples: 1024
# Fixed std of the Gaussian policy likelihood (rescales the Fisher).
sigma: 1.0
# separate (one penalty per earlier task) | online (running Fisher, decay gamma)
mode: separate
gamma: 1.0
