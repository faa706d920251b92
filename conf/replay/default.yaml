# Replay state of a continual run: a buffer per task and a reservoir subset of earlier tasks
# (Algorithm 1, line 4: W~_i = W_i ∪ subset of W_0 … W_{i-1}).
_target_: mope.replay.ContinualReplay
# Capacity of the reservoir of earlier tasks' samples.
history_size: 10000
seed: ${seed}
# Where the history (and, when set, the task data) lives; null keeps task data where it is
# (a memory-mapped dataset stays on disk).
device: null
