# mope — top-level config. Groups mirror the code folders (see README "Configuration").
# `scenarios` holds every scenario spec (one file each in conf/scenarios/, so that
# `scenarios.<name>.<field>=...` changes one); `scenario` names the one that single-scenario stages
# (expert, collect) use: `python train.py scenario=roundabout`. (The folder is not called `scenario/`
# because Hydra would then read `scenario=roundabout` as a config-group choice.)
defaults:
  - env: metadrive
  - scenarios@scenarios.intersection: intersection
  - scenarios@scenarios.circular: circular
  - scenarios@scenarios.roundabout: roundabout
  - scenarios@scenarios.urban: urban
  - tasks: paper
  - policy: mope
  - method: mope
  - replay: default
  - expert: sac
  - dataset: default
  - logger: tensorboard
  - hydra: default
  - _self_
  # After _self_, so that a protocol can set stage options too.
  # heldout (default: unseen maps) | paper (the authors' one map, random traffic): conf/protocol/
  - protocol: heldout

# What `python train.py` does: continual = the task stream (tasks.order) with `method` (MoPE) on the
# experts' datasets (the shipped experts', collected on first use), evaluated after every task.
# Other stages: demo (drive every scenario with the scripted driver), expert, expert_eval, collect,
# case_generalization.
stage: continual
scenario: intersection
seed: 0
# Torch CPU threads per process (1 is fastest for the small networks used here).
num_threads: 1

demo:
  # Scenarios the demo drives, one episode each (a name list; defaults to all four).
  scenarios: [intersection, circular, roundabout, urban]
  episodes: 1
  # Cap on steps per demo episode (the scenario horizon applies too).
  max_steps: 400

# stage=expert_eval: an expert's held-out success (mope/experts/evaluate.py).
expert_eval:
  # The policy file (null: this scenario's expert, ${expert.out_dir}/policy.pt; `routed`: the shipped
  # intersection / circular / roundabout experts, each step driven by the expert of the route segment,
  # as case generalization's default labeler, e.g. `stage=expert_eval scenario=urban expert_eval.policy=routed`).
  policy: null
  episodes: 100
  # Skip the first `offset` held-out seeds (pick a snapshot on one block, quote it on the next).
  offset: 0
  # Simulator worker processes (0: in this process, the fastest: docs/experiments.md "Evaluation speed").
  num_workers: 0
  # Write eval.json next to the policy (false: only the run folder's expert_eval.json).
  write_eval_json: true

# stage=expert_select: rank a training run's snapshots on many held-out episodes, quote the chosen
# one on the next block of held-out seeds, ship it to experts/<backend>/<scenario>/ (mope/experts/select.py).
expert_select:
  # How many actors (best training-time evaluations first) to play.
  candidates: 4
  # Or the candidate files themselves, relative to expert.out_dir (e.g. [snapshots/policy_00170000.pt]).
  files: null
  select_episodes: 100
  report_episodes: 100
  num_workers: 0
  # Copy the chosen policy.pt and its eval.json into experts/<backend>/<scenario>/.
  ship: true

# Names result folders of sweeps; experiment configs set it.
experiment_name: default
# Names the method's row in results and reports (default: the method's name). Give variants of
# one method their own, e.g. `label=mope_joint method.schedule=joint`: the result folder and the
# report's row follow it.
label: ${method.name}

# The continual loop (stage=continual, mope/continual.py). The task stream is `tasks.order`
# (group conf/tasks/: `tasks=reverse`, or `tasks.order=[circular,roundabout]`).
continual:
  # Gradient steps per task (before Algorithm 1's tolerance, if the method sets one), batch size, Adam.
  # 20000 steps with a cosine rate since session 10 (before: 5000, constant): joint BC on MetaDrive went
  # from 0.83 / 0.75 / 0.37 x its experts to 1.10 / 0.91 / 0.99 x (3 seeds; docs/results.md, session 10:
  # the budget is the lever; cosine against a constant rate at 20000 steps is not separated).
  steps_per_task: 20000
  batch_size: 512
  lr: 1.0e-3
  # constant | cosine (half a cosine down to lr * lr_final_ratio over each task's steps) |
  # step (x sqrt(lr_final_ratio) at 50 % and at 75 % of the steps). Per fit: with MoPE's
  # method.schedule=phased the gate phase (the last steps) trains at the low end of the cosine.
  lr_schedule: cosine
  lr_final_ratio: 0.01
  weight_decay: 0.0
  grad_clip: null
  # Polyak averaging: an exponential moving average of the trained weights (decay, e.g. 0.999)
  # replaces the last iterate at the end of every task (null: off). Not with validation.keep_best.
  ema_decay: null
  log_every: 100
  # Held-out episodes for a validation loss (TensorBoard: val/loss_bc/<scenario>). The last
  # `fraction` of each dataset's episodes are kept out of training and out of the reservoir
  # (0: train on everything, no validation). `tasks`: what val/loss_bc is, the current task's
  # held-out loss (current) or the mean over the tasks so far (seen). `keep_best`: at the end of
  # each task, go back to the weights with the lowest val/loss_bc (early stopping, fixed budget).
  validation:
    fraction: 0.0
    every: 500
    tasks: current
    keep_best: false
  # DAgger (mope/dagger.py): after a task's training, `rounds` times, the learner drives `episodes`
  # train-seed episodes of the task's scenario, the task's expert labels every state it visited,
  # those rows join the task's data and the learner trains `steps` more steps (0 rounds: off).
  # Every method; the task stream only (case generalization aggregates in its own iterations).
  dagger:
    rounds: 0
    episodes: 20
    steps: 2000
  # Test-time variants without training again: the result folder of a run of the same training
  # config (its `out_dir`). Each task's weights are read from that run's checkpoint instead of
  # being trained, then evaluated with this config, whose test-time keys may differ
  # (mope.continual.TEST_TIME_KEYS: policy.route_threshold, method.head_selection and the bandit's
  # settings, continual.eval). E.g. OWL's oracle-head row beside its bandit row:
  #   label=owl_oracle method=owl method.head_selection=oracle continual.trained_from=<owl run folder>
  # null: train (the default).
  trained_from: null
  # Fixed result folder, so running the same command again resumes at the first unfinished task.
  out_dir: runs/continual/${experiment_name}/${env.backend}${protocol.suffix}/${tasks.name}/${label}/seed=${seed}
  progress: true
  eval:
    # Held-out episodes per scenario after every task (the first `episodes` eval seeds of each scenario).
    episodes: 20
    # Episodes per scenario after the last task (Table 1's row; null: `episodes`). More here buys
    # a tighter final number without paying for it after every task.
    final_episodes: null
    # Skip the first `offset` held-out seeds of every scenario (e.g. 100: the block on which
    # `stage=expert_select` quotes the shipped experts, so a cloned policy meets its expert's episodes).
    offset: 0
    # Simulator worker processes (one env each; actions are batched across them). 0 (default): the
    # episodes run in this process, 2-4x faster than through one worker (the per-step pipe round trip;
    # docs/experiments.md "Evaluation speed"); results do not depend on it.
    num_workers: 0
    # Scenarios evaluated after every task (null: the task stream's).
    scenarios: null
    # Also evaluate the untrained policy (the b_i of GEM's forward transfer).
    initial: true
