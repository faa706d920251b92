# Naive fine-tuning: behaviour cloning on each task in turn (lower bound).
defaults:
  - common/imitation@_here_
  - _self_
  # The network this method trains (`policy=<name>` on the command line replaces it).
  - override /policy@_global_.policy: mlp

_target_: mope.cl_baselines.finetune.Finetune
name: finetune
