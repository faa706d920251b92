# @package _global_
# The held-out protocol (default): every episode's seed picks its own map and traffic; training
# episodes draw from scenarios.<name>.train_seeds, evaluation from the disjoint eval_seeds
# (100000+), so a policy is tested on maps it never saw. A stricter test than the paper ran.
protocol:
  name: heldout
  # Appended to the backend in result and expert folders (empty: the folders of earlier sessions).
  suffix: ""
