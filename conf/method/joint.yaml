# Joint training on every task's data so far (upper bound).
defaults:
  - common/imitation@_here_
  - _self_
  # The network this method trains (`policy=<name>` on the command line replaces it).
  - override /policy@_global_.policy: mlp

_target_: mope.cl_baselines.joint.Joint
name: joint
# Re-initialise the policy before every task (joint BC from scratch on the union so far: the
# imitation ceiling); false continues from the previous task's weights.
from_scratch: false
# Train task i for (i + 1) × continual.steps_per_task steps, in proportion to the union's size, so
# that every dataset gets the passes one task alone gets. Default since session 23: with a fixed
# budget joint BC from scratch under-fits (MetaDrive held-out action MSE 0.0130 / 0.0057 / 0.0370
# at 20k steps, 0.0042 / 0.0018 / 0.0132 at 60k, same data) and kept 0.74 x the intersection expert;
# scaled, 0.97 x (docs/results.md, 3 seeds). false: every task the same budget (before session 23).
scale_steps: true
