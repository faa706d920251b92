# Replay state of a continual run: a buffer per task and a reservoir subset of earlier tasks
# (Algorithm 1, line 4: W~_i = W_i ∪ subset of W_0 … W_{i-1}).
_target_: mope.replay.ContinualReplay
# Capacity of the reservoir of earlier tasks' samples.
history_size: 10000
# Share of every training batch drawn from this history by the methods that replay it (er, pen,
# mope read it as their `history_ratio`), so that they compare on equal terms. null (default)
# samples W~_i = current ∪ history uniformly, as Algorithm 1 reads (a share of
# history_size / (N_task + history_size), ~17 % with 50k-transition datasets). Measured on MetaDrive
# (seed 0, full budget, docs/results.md): PEN averaged 0.567 with null and 0.200 with 0.5.
history_share: null
seed: ${seed}
# Where the history (and, when set, the task data) lives; null keeps task data where it is
# (a memory-mapped dataset stays on disk).
device: null
