# Plain MLP policy (finetune, joint, ER, EWC). obs_dim / action_dim are filled from the env spec:
# policy = instantiate(cfg.policy)(obs_dim=..., action_dim=...)
_target_: mope.modules.make_policy
_partial_: true
_convert_: all
name: mlp
hidden_sizes: [256, 256]
# tanh | clamp | none: how the last linear layer is squashed into [-1, 1].
squash: tanh
