# @package _global_
# Scenario adaptation with small budgets: the whole 7 methods × 3 seeds grid as a quick check
# (not the paper's numbers).
#   python train.py +experiment=scenario_adaptation_quick -m seed=0,1,2 hydra/launcher=joblib hydra.launcher.n_jobs=2
#
# Cost ESTIMATE (not a measurement), 2-core laptop, 2 jobs at a time, one eval worker each:
# - training: 3 tasks × 1000 steps × 512 samples ≈ 1.5M samples per run; at ~100k samples/s (MLP,
#   width 256, 1 thread) ≈ 15 s, MoPE / PEN (~0.45×) ≈ 35 s; 21 runs ≈ 7 core-min.
# - evaluation: (initial + 3 tasks) × 3 scenarios × 5 episodes = 60 episodes per run; at ~300 env
#   steps/s per worker that is 80 s per run at 400 steps per episode, 200 s if every episode runs
#   to the 1000-step horizon; 21 runs ≈ 28–70 core-min, plus env rebuilds (3 per evaluation,
#   a few s each, ≈ 10 core-min).
# - total ≈ 45–90 core-min ≈ 25–45 min wall on 2 cores; within 60 min.
# Not included: collecting the datasets. They are the default ones (the same dataset settings as
# `python train.py` and the full grid), so once collected every variant reuses them.
defaults:
  - scenario_adaptation
  - _self_

experiment_name: scenario_adaptation_quick

continual:
  steps_per_task: 1000
  log_every: 50
  eval:
    episodes: 5
    final_episodes: null
    # One simulator per job: two parallel jobs fill the two cores.
    num_workers: 0

hydra:
  sweeper:
    params:
      seed: 0,1,2
