# Expert dataset collection (mope/experts/datasets.py): `python train.py stage=collect scenario=...`.
# Datasets land in `root/<backend>/<scenario>/<hash>/`; the hash covers this node, the scenario,
# the env and the expert's sha256, so an unchanged config reuses the dataset.
root: runs/datasets
# The expert to roll out: `auto` = the shipped expert experts/<backend>/<scenario>/policy.pt where the
# repository has one, else the one `stage=expert` trained (${expert.out_dir}/policy.pt);
# `shipped` or `trained` = only that one; or a path to a policy.pt.
expert: auto
# Transitions to store (collection stops after the episode that reaches it).
transitions: 50000
# Keep only episodes that reach the destination.
only_success: true
# Std of Gaussian noise added to the executed action (the stored label is the expert's mean action).
noise_std: 0.0
# Seed of the collecting episodes. Not the run's `seed`: the seeds of a sweep share one dataset
# per scenario, so they vary the learner, not its data.
seed: 0
# Give up after this many episodes even if `transitions` is not reached.
max_episodes: 2000
# A progress bar per dataset on stderr (a line every 30 s when stderr is a log file); not part of the dataset's key.
progress_bar: true
