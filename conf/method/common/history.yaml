# Options of the methods that replay the reservoir of earlier tasks (ER, PEN, MoPE).
# Share of every batch drawn from the history: the shared replay.history_share (null: the union, uniformly).
history_ratio: ${replay.history_share}
