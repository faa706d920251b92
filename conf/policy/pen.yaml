# Progressive expert network: the MoPE columns with no gate; the newest column acts (ablation).
_target_: mope.modules.make_policy
_partial_: true
_convert_: all
name: pen
hidden_sizes: [256, 256]
num_experts: 1
squash: tanh
# Each column's output layer starts at exactly 0 (the paper's θ_0 = 0); false: PyTorch's default init, as the MLP has;
# later: column 0 at the default init, every later column at 0.
zero_init_output: true
