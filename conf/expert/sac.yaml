# SAC expert per scenario (mope/experts/trainer.py). Network sizes come from the env specs.
# The output folder is fixed by the config (not Hydra's timestamped run dir): running the same
# command again resumes from its last checkpoint.
out_dir: runs/experts/${env.backend}${protocol.suffix}/${scenario}
# Total env frames, and the uniformly random frames collected before the policy acts / learning starts.
frames: 300000
warmup_frames: 5000
# Env frames per collector batch, and gradient updates per env frame (update-to-data ratio).
frames_per_batch: 100
utd_ratio: 1.0
# Collector worker processes, one env each (1: the env runs in the training process).
num_workers: 1
batch_size: 256
buffer_size: 300000
hidden: [256, 256]
activation: relu
lr: {actor: 3.0e-4, critic: 3.0e-4, alpha: 3.0e-4}
gamma: 0.99
tau: 0.005
alpha_init: 1.0
# "auto" = -|A| (from the action spec), or a number.
target_entropy: auto
# A LayerNorm after every hidden layer of the critics (RLPD, Ball et al. 2023; with
# demonstrations.ratio it keeps the critics from extrapolating wildly off the data).
critic_layer_norm: false
# Update path: fused (SACLoss's losses on plain tensors, twin Q as one ensemble; faster) or sacloss.
update: fused
# Evaluation on the scenario's held-out eval seeds (deterministic actions).
eval:
  every_frames: 10000
  episodes: 10
  # Keep every evaluated actor as snapshots/policy_<frames>.pt (10 episodes cannot rank actors;
  # `stage=expert_select` on 100+ episodes does).
  keep_snapshots: true
  # With actor_ema set: evaluate the average too, on the same episodes (eval_ema/* in TensorBoard);
  # false only writes its files.
  ema: true
# Exponential moving average of the actor's weights (Polyak averaging of the policy), stepped after
# every update that moves the actor: a decay in (0, 1), e.g. 0.9999 (an average over the last ~10k
# updates), or null (off). Training never reads it; at every evaluation it is written to
# policy_ema.pt and snapshots_ema/policy_<frames>.pt, which stage=expert_select ranks like any other
# file ('expert_select.files=[snapshots_ema/policy_00150000.pt]'). Not part of the expert's identity:
# it can be switched on when a run is resumed, and then starts from that run's actor. Session 26: the
# mean of a finished run's snapshots removed its collapses (mope.experts.average).
actor_ema: null
# Warm start: a policy.pt (e.g. experts/metadrive/roundabout/policy.pt, same hidden sizes) whose
# actor weights start training (null: random init). With a warm start the warm-up frames are
# collected by that actor, not uniformly at random, so the critics learn its own state distribution.
init_policy: null
# Gradient updates at the start of training that step only the critics (the actor and alpha stay
# fixed: policy evaluation of the starting actor before it follows Q; 0: off).
critic_pretrain_updates: 0
# Target-critic rate (Polyak tau) during those updates, e.g. 0.05 so that the values of long episodes
# converge before the actor follows them (null: expert.tau throughout).
critic_pretrain_tau: null
# Actuator noise in the collector's envs only (mope/envs/actuator.py): the env executes
# clip(action + bias + std * N(0, 1)), with bias ~ N(0, bias_std^2) redrawn every episode, while the
# replay buffer keeps the commanded action, so the actor learns commands that still succeed when
# perturbed (driving with margin). Numbers, or one per action dimension ([steering, acceleration]).
# Evaluation and dataset collection drive clean actuators. 0 / 0: off. Session 20: a +0.03 steering
# offset took the MetaDrive intersection expert from 9 / 10 to 5 / 10 held-out episodes.
actuator_noise: {std: 0.0, bias_std: 0.0}
# Episodes of the backend's scripted driver put in the replay buffer before training (0: none).
demonstrations:
  episodes: 0
  # Weight of a behaviour-cloning term on the demonstrations added to every actor loss
  # (loss_bc = w * ||mean action - demo action||^2; 0: off, the demonstrations are only replay data).
  bc_weight: 0.0
  # Who drives the demonstrations: scripted (the backend's scripted driver) | gap_acceptance
  # (the scripted driver that also brakes while a vehicle's route would cross its own within 2 s
  # of it, mope/envs/yielding.py: it yields at the unprotected left turn) | init_policy (the
  # warm start's own deterministic actor: with bc_weight it anchors the actor where it started) |
  # policy (the deterministic actor of demonstrations.policy, e.g. an earlier expert, while the
  # trained actor starts from scratch or from init_policy).
  source: scripted
  # The demonstrator's policy.pt for source=policy (null otherwise).
  policy: null
  # source=gap_acceptance: fields of the yielding rule (mope.envs.yielding.GapAcceptance) that
  # differ from its defaults, e.g. {time_gap: 1.5, brake: -0.5}; part of the expert's identity.
  # Empty: the defaults (path_width 3 m, time_gap 2 s, go_speed 9 m/s, go_accel 2.5 m/s^2, ...).
  gap_acceptance: {}
  # Keep only the demonstration episodes that reached their destination (episodes counts those
  # driven; the run prints how many were kept).
  successful_only: false
  # Anneal bc_weight linearly to 0 over this many actor updates (after any critic pre-training;
  # 0: a fixed weight).
  bc_decay_updates: 0
  # fixed: loss_bc as above | q: times the batch's mean |Q(s, pi(s))| (detached), TD3+BC's
  # normalisation (Fujimoto & Gu 2021), so that bc_weight weighs imitation against the Q term at
  # any return scale (TD3+BC's alpha = 2.5 is bc_weight = 0.4). Needs update=fused.
  bc_scale: fixed
  # What the BC term pulls the actor to on the demonstration states: demonstrator (the
  # demonstrations' own actions) | init_policy (the warm start's deterministic actions there: an
  # anchor to where the actor started, while the demonstrations stay replay data). Session 20: a
  # warm-started intersection expert's steering differs from the gap-acceptance driver's by +0.19 on
  # average on the driver's states, so anchoring it to the demonstrator moved it off its own driving.
  bc_target: demonstrator
  # Share of every batch drawn from the demonstrations, kept in their own buffer for the whole run
  # (RLPD's symmetric sampling: 0.5). 0: the demonstrations are ordinary replay data and age out.
  ratio: 0.0
checkpoint_every_frames: 10000
log_every_frames: 1000
# Episodes in the rolling train/success and train/return.
train_window: 50
progress_bar: true
