# SLURM through Hydra's submitit launcher: each sweep job becomes one array task.
#   python train.py +experiment=scenario_adaptation -m seed=0,1,2 hydra/launcher=slurm \
#       hydra.launcher.partition=<yours> hydra.launcher.account=<yours>
# Values are placeholders sized for one full scenario-adaptation run (3 tasks, 20 eval episodes per
# scenario); change them on the command line as above.
defaults:
  - submitit_slurm

# Minutes per job: a full run is estimated at well under an hour; this leaves room.
timeout_min: 180
# One process: training and (continual.eval.num_workers: 0) the simulator; raise it with num_workers.
cpus_per_task: 1
gpus_per_node: 0
mem_gb: 16
# null: the cluster's default partition / account.
partition: null
account: null
# Jobs of the array that run at once.
array_parallelism: 32
# A job that hits its time limit is requeued; the loop resumes it at its first unfinished task
# (continual.out_dir is fixed per job), so a retry loses at most one task's training.
max_num_timeout: 2
# Logs and pickled jobs of submitit.
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
