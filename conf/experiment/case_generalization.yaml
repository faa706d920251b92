# @package _global_
# Case generalization (paper §IV-C, Fig. 4, Fig. 7): the dynamic progressive optimization loop on `urban`.
# Each method first learns the scenario-adaptation stream (tasks.order), then runs `iterations` rounds of
# evaluate on urban's held-out seeds → collect failure cases on urban train seeds → the labeler labels
# them and drives those seeds (DAgger-style aggregation) → the method learns them as a new task.
#   python train.py +experiment=case_generalization -m seed=0,1,2   # 4 methods × 3 seeds
#   python -m mope.report runs/continual/case_generalization
# Results: runs/continual/case_generalization/<backend>/<task order>/<method>/seed=<seed>/results.json
# (continual.out_dir, with the stream's own run in its stream/ folder); rerunning the command resumes
# each job at its first unfinished stream task or iteration.
stage: case_generalization
experiment_name: case_generalization

case_generalization:
  # The scenario whose failure cases are aggregated (new to the stream).
  scenario: urban
  # Rounds of probe → aggregate → learn (Fig. 4 shows iterations 0 … N; the paper uses 3).
  iterations: 3
  # Held-out episodes per evaluation (the first eval seeds of the scenario, the same for every method).
  eval_episodes: 50
  # Probe episodes per iteration, drawn from the scenario's train seeds (never its eval seeds).
  probe_episodes: 50
  # Keep only the last `failure_window` states of each failure episode (null: every visited state).
  failure_window: null
  # Leave out the labeler's own states (its drives of the failure seeds) whose speed feature obs[3] is below this;
  # null keeps them all. 0.02 drops its standstills, where 0.93 of the labels are a yield's brake (docs/results.md,
  # highway-env's case generalization, session 45); the policy's states are always kept.
  labeler_min_speed: null
  # How the earlier iterations' data W_1 ... W_(k-1) enter iteration k's training set. `reservoir` (the paper's
  # Algorithm 1): only through the reservoir's sample of history (replay.history_size rows, shared with the stream's
  # tasks). `all`: every earlier W_j in full beside W_k (DAgger's aggregate), and the reservoir's sample as before.
  earlier_iterations: reservoir
  # Who labels the failure states and drives the failure seeds. `shipped`: the shipped SAC experts
  # experts/<backend>/<kind>/policy.pt of the stream's scenario kinds, each state routed to the expert of
  # its route segment (the env's `segment` info). A policy.pt path: one expert for every state (e.g.
  # runs/experts/${env.backend}/urban/policy.pt from `stage=expert scenario=urban`). A mapping
  # {intersection: path, circular: path, roundabout: path}: route to those experts. `scripted` (MetaDrive and
  # highway-env): the backend's privileged scripted driver with the yielding rule below; it labels every state of the
  # probe episodes online, from the live simulator (DAgger's labels), and drives the failure seeds itself.
  labeler: shipped
  # labeler=scripted only: the gap-acceptance rule of each backend's driver (fields of mope.envs.yielding.GapAcceptance);
  # a run takes the one of its env.backend, e.g. `++case_generalization.gap_acceptance.metadrive.turn_speed=5.5`.
  gap_acceptance:
    # Session 43's rule "S43" (experts/README.md, "Session 43"): session 41's "S41" + keeping to the outer lane at
    # roundabouts. Fresh simulator per episode, the paper protocol's urban: 0.96 of seeds 100000-100049 (the held-out
    # episodes this experiment evaluates on), 0.91 of the unseen 100050-100149 (S41: 0.78 / 0.79). On held-out urban
    # (random maps) S43 drives 0.70 of 50 and S43 + turn_speed: 5.5 0.82 (that variant drives 0.80 / 0.91 on paper).
    metadrive: {stop_margin: 5, pursuit: 0.6, pursuit_min: 3, roundabout_speed: 5.5, lane_change_lookahead: 3,
                curve_compensation: 1, roundabout_decel: 1.5, alongside_guard: 2, roundabout_path_width: 5,
                roundabout_right_lane: 1}
    # Session 44 (experts/README.md, "Session 44"): the rule's defaults + `rear_guard: 3.5` (go on rather than stop in
    # front of a vehicle about to close the gap; highway-env's traffic never yields at its roundabouts). Held-out urban:
    # 0.91 of seeds 100000-100099 (the first 50 are this experiment's eval episodes), 0.915 of the unseen
    # 100100-100299; the defaults alone 0.83 of the first 100.
    highway: {rear_guard: 3.5}
  # Fig. 7: iteration-0 failure cases rendered top-down before (π_0) and after (π_N); 0 disables.
  renders: 2
  # Play the labeler itself once on the same held-out episodes as every iteration (same runner, seeds and simulator
  # settings): results.json's `labeler_eval`, Fig. 4's dashed line. A measurement only, not part of the run's
  # identity; rerunning a finished run's command adds it to a record written before it existed.
  eval_labeler: true
  # Simulator worker processes for evaluation, probes and the labeler's rollouts (0: in this process).
  num_workers: 0

hydra:
  sweep:
    dir: runs/multirun/${experiment_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      # A method on the command line (`-m method=mope,pen`) replaces this list.
      method: mope,er,ewc,finetune
