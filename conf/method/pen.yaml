# PEN: a new progressive column per task, no gate (the MoPE ablation); trains on W~_i.
defaults:
  - common/imitation@_here_
  - common/history@_here_
  - _self_
  # The network this method trains (`policy=<name>` on the command line replaces it).
  - override /policy@_global_.policy: pen

_target_: mope.cl_baselines.pen.PEN
name: pen
