# OWL: per-task heads, EWC on the shared trunk, an exponential-weights bandit over heads at test
# time driven by episode returns (no task label).
defaults:
  - common/imitation@_here_
  - _self_
  # The network this method trains (`policy=<name>` on the command line replaces it).
  - override /policy@_global_.policy: owl

_target_: mope.cl_baselines.owl.OWL
name: owl
# λ of the trunk's EWC: EWC's (conf/method/ewc.yaml) since session 15, carried over, not swept for OWL.
ewc_lambda: 100000.0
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
