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
# Train task i for (i + 1) × continual.steps_per_task steps (in proportion to the union's size).
scale_steps: false
