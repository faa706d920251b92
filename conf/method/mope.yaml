# MoPE (Algorithm 1): new column + gate output per task, old columns frozen, trained on W~_i.
defaults:
  - common/imitation@_here_
  - common/history@_here_
  - _self_
  # The network this method trains (`policy=<name>` on the command line replaces it).
  - override /policy@_global_.policy: mope

_target_: mope.mope_method.MoPE
name: mope
# What trains on what (mope/mope_method.py): joint (one loss through gate and new column on
# every batch: the gate collapses onto the newest expert) | split (the new column imitates the
# current task's rows; the gate learns on every row from the experts' detached outputs) | phased
# (the column first, then the gate alone for the last `gate_phase` of the steps).
schedule: split
# split / phased: the rows the new column imitates: current (its own task's) | all (as PEN).
column_data: current
gate_phase: 0.3
# The gate's loss (and the joint schedule's loss): weighted (eq. 13: sum_m w_m ||h_m - y||^2 on
# detached experts) | mixed (authors' code: ||sum_m w_m h_m - y||^2) | classify (split/phased:
# cross-entropy against each row's lowest-error expert, eq. 13's minimiser as a classifier) | task
# (split/phased: cross-entropy against the expert of the row's own task: the gate learns to
# recognise the task from the state; it sees no task label at test time).
# Default since session 6: task (with gate_balance and conf/policy/mope.yaml's gate_hidden [256] and
# routing top1). highway-env, 3 seeds: final 0.833 against 0.527 for classify/soft/linear on seed 0
# (docs/results.md "session 6").
loss: task
# classify: a row goes to the earliest expert within this imitation error of the best (ties to the
# older, trained experts).
gate_margin: 0.0
# Weigh every task present in a batch equally in the gate's loss (by the rows' task_id).
gate_balance: true
# Re-initialise the gate before each new task (the authors' code builds a new gate per task).
reset_gate: false
# Weight beta of beta * mean gate entropy (eqs. 16-17): > 0 sparser, < 0 smoother, 0 off.
entropy_weight: 0.0
# Eq. 14: least-squares step on the new expert's output layer at the end of each task.
least_squares: false
least_squares_samples: 4096
ridge: 1.0e-3
# Algorithm 1's tolerance Gamma on the output difference (null: off), and the extra-step cap.
tolerance: null
tolerance_max_steps: 0
tolerance_check_every: 100
