# Mixture of Progressive Experts: one column per task, softmax gate over the experts' actions.
# The authors' released columns: hidden_sizes: [1024, 2048, 1024, 1024, 256].
_target_: mope.modules.make_policy
_partial_: true
_convert_: all
name: mope
hidden_sizes: [256, 256]
num_experts: 1
# state (paper, eq. 11 on X_t) | actions (authors' code: concatenated expert actions) | both
gate_input: state
# Initial gate probability of an added expert; null gives it an equal share 1/M.
new_expert_prior: null
# Hidden ReLU widths of the gate before its softmax layer ([]: the paper's linear gate; hidden layers need
# gate_input=state, so give gate_hidden=[] with gate_input=actions or both). Default since session 6: [256].
gate_hidden: [256]
# softmax (eq. 11: one softmax layer over the experts; every later task retrains the old experts'
# logits) | cascade (one binary "this task, not an earlier one" decision per added expert, frozen
# after its task: later tasks can take states from older experts but not move them between them).
# Default since session 12: cascade. MetaDrive, 3 seeds: final 85.1 +- 14.5 against 78.9 +- 24.4 for
# softmax; circular's R[T-1,1] - R[1,1] -1.0 +- 15.5 against -14.7 +- 40.2 (docs/results.md "session 12").
gate_structure: cascade
# How the gate acts at test time: soft (eq. 12's mixture) | top1 (the largest-weight expert alone).
routing: top1
# With the cascade and top1: the newest expert whose decision d_k reaches this value acts (null: the
# largest chain weight). Below 0.5 ambiguous states go to the newer expert. Test-time only. Default
# since session 14: 0.2. MetaDrive, 5 seeds, its own runs (continual.trained_from the argmax runs):
# final 90.9 +- 1.7 against 87.6 +- 6.9 for null and 85.6 +- 5.7 for PEN (paired +5.3 +- 6.2, not resolved);
# highway-env: the same 450 outcomes as null (docs/results.md, sessions 13-14). Only with
# gate_structure=cascade and routing=top1: set policy.route_threshold=null for softmax or soft.
route_threshold: 0.2
squash: tanh
# squashed (each expert squashed, then mixed) | raw (authors' code: linear outputs mixed, then squashed)
mix: squashed
# Each column's output layer starts at exactly 0 (the paper's θ_0 = 0); false: PyTorch's default init, as the MLP has;
# later: column 0 at the default init, every later column at 0.
zero_init_output: true
