# Experience replay from the reservoir of earlier tasks (conf/replay).
defaults:
  - common/imitation@_here_
  - common/history@_here_
  - _self_
  # The network this method trains (`policy=<name>` on the command line replaces it).
  - override /policy@_global_.policy: mlp

_target_: mope.cl_baselines.er.ER
name: er
