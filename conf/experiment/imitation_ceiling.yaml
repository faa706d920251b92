# @package _global_
# The imitation ceiling (issue 11): how much of each SAC expert behaviour cloning keeps, before
# any continual learning. Joint BC re-initialised before every task (method.from_scratch) on four
# task orders: each scenario alone (one-task BC) and the paper's stream, whose last row is joint BC
# from scratch on the union of all three datasets, trained for 3 x continual.steps_per_task steps
# (conf/method/joint.yaml: scale_steps, the default since session 23).
#   python train.py +experiment=imitation_ceiling -m seed=0,1,2
#   python -m mope.report runs/continual/imitation_ceiling        # its "imitation ceiling" table
# The report sets each row beside the shipped expert's own success (experts/<backend>/<s>/eval.json).
# Only the last row of each run counts: earlier rows of the paper order get a few episodes.
defaults:
  - override /method: joint
  - _self_

stage: continual
experiment_name: imitation_ceiling

method:
  from_scratch: true

continual:
  eval:
    episodes: 5
    final_episodes: 100
    # Seeds 100100-100199 of every scenario: the block each shipped expert's eval.json is quoted on.
    offset: 100
    initial: false
    num_workers: 0

hydra:
  sweep:
    dir: runs/multirun/${experiment_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      tasks: only_intersection,only_circular,only_roundabout,paper
