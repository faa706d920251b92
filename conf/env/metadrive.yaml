# MetaDrive 0.4.3, physics only (no rendering, no asset download).
backend: metadrive
# Physics steps of 0.02 s per env step (5 → 10 Hz control, as MetaDrive's default).
decision_repeat: 5
# MetaDrive's own log level (its INFO lines are noisy in multi-process runs).
log_level: WARNING
