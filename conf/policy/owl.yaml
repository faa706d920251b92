# OWL's multi-head policy: a shared trunk (these widths) and one linear head per task.
_target_: mope.modules.make_policy
_partial_: true
_convert_: all
name: owl
hidden_sizes: [256, 256]
num_heads: 1
squash: tanh
