"""``stage=expert``: train one SAC expert per scenario, resumably.

The recipe: ``make_expert_env_factory -> make_actor / make_qvalue -> make_loss -> make_optimizer
-> make_replay_buffer -> make_collector``, then one explicit loop. Everything lands in the
config-determined ``expert.out_dir`` (``runs/experts/<backend>/<scenario>/``):

- ``checkpoint/``: ``state.pt`` (networks, optimiser, α, RNG, counters; ``weights_only``-loadable)
  and ``buffer/`` (the replay buffer), written as ``checkpoint.tmp/`` and renamed into place.
- ``policy.pt``: the small actor file (:func:`mope.experts.checkpoint.save_policy`), the latest one;
  ``policy_best.pt`` the one of the best held-out evaluation so far; ``snapshots/policy_<frames>.pt``
  every evaluated actor (``expert.eval.keep_snapshots``), to rank later on many more episodes.
- with ``expert.actor_ema`` set: ``policy_ema.pt`` and ``snapshots_ema/policy_<frames>.pt``, the
  exponential moving average of the actor's weights at each evaluation (evaluated on the same episodes
  when ``expert.eval.ema``), a shadow that does not change what is learnt.
- ``logs/``: TensorBoard curves (``eval/*``, ``train/*``), continued across resumes.

A checkpoint is taken after a collected batch is in the replay buffer and before the updates
that follow it; a resumed run does those updates first, so its next losses equal the
uninterrupted run's (the simulator's in-flight episode cannot be saved: collection restarts
with a fresh episode).
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase

from mope.config import ConfigError, check_choice, require, to_container
from mope.envs.factory import episode_cap, make_env_factory, make_isolated_env, task_identity
from mope.envs.yielding import GapAcceptance
from mope.io import atomic_write_text
from mope.modules.averaging import ParameterEMA
from mope.experts.checkpoint import (atomic_torch_save, changed_keys, config_hash, file_sha256, publish_dir,
                                    recover_published, save_policy)
from mope.experts.buffer_io import load_buffer, save_buffer
from mope.experts.demos import scripted_demonstrations
from mope.experts.sac import ACTIVATIONS, BATCH_KEYS, UPDATES, SACUpdater, make_actor, make_loss, make_optimizer, make_qvalue

#: ``expert`` keys that may change between a run and its resume (they do not change what is learnt).
#: ``actor_ema`` is among them: the average is a shadow of the actor that training never reads, so it can be
#: switched on when a run is resumed (it then starts from that run's actor).
SCHEDULE_KEYS = ("frames", "eval", "checkpoint_every_frames", "log_every_frames", "progress_bar", "num_workers",
                 "out_dir", "train_window", "actor_ema")
STATE_FILE = "state.pt"


# ----------------------------------------------------------------------------------------- config
#: The demonstration episodes of a run with seed k are driven from scenario seed k + this offset (far
#: from the train and held-out seeds' own use), so a resume and `scripts/diagnose.py anchor` rebuild them.
DEMO_SEED_OFFSET = 10_000_019
#: The actuator-noise generator of a collector env with seed k is seeded with k + this offset.
ACTUATOR_SEED_OFFSET = 20_000_003

def check_expert_config(ex: Any) -> None:
    """Validates the ``expert`` node; raises :class:`ConfigError` naming the offending key."""

    def positive_int(key: str, allow_zero: bool = False) -> int:
        v = ex.get(key) if "." not in key else ex.get(key.split(".")[0]).get(key.split(".")[1])
        ok = isinstance(v, int) and not isinstance(v, bool) and (v >= 0 if allow_zero else v > 0)
        require(ok, f"expert.{key}", f"got {v!r}; it must be an integer {'>= 0' if allow_zero else '> 0'}")
        return v

    for key in ("frames", "frames_per_batch", "batch_size", "buffer_size", "num_workers", "checkpoint_every_frames",
                "log_every_frames", "train_window", "eval.every_frames"):
        positive_int(key)
    positive_int("warmup_frames", allow_zero=True)
    positive_int("eval.episodes", allow_zero=True)
    positive_int("demonstrations.episodes", allow_zero=True)
    ema = ex.get("actor_ema")
    require(ema is None or (isinstance(ema, (int, float)) and not isinstance(ema, bool) and 0.0 < ema < 1.0),
            "expert.actor_ema", f"got {ema!r}; it must be a decay in (0, 1) (e.g. 0.9999) or null (no average)")
    bc = ex.demonstrations.get("bc_weight", 0.0)
    require(isinstance(bc, (int, float)) and not isinstance(bc, bool) and bc >= 0, "expert.demonstrations.bc_weight",
            f"got {bc!r}; it must be a number >= 0")
    source = ex.demonstrations.get("source", "scripted")
    check_choice(source, ("scripted", "gap_acceptance", "init_policy", "policy"), "expert.demonstrations.source")
    require(source != "init_policy" or ex.get("init_policy"),
            "expert.demonstrations.source", "init_policy demonstrations need expert.init_policy (a policy.pt)")
    demo_policy = ex.demonstrations.get("policy")
    require(source != "policy" or (isinstance(demo_policy, str) and Path(demo_policy).is_file()),
            "expert.demonstrations.policy", f"source=policy needs the path of an existing policy.pt "
            f"(e.g. experts/<backend>/<scenario>/policy.pt); got {demo_policy!r}")
    require(source == "policy" or demo_policy is None, "expert.demonstrations.policy",
            f"is only read with expert.demonstrations.source=policy (source is {source}); set it to null")
    rule = ex.demonstrations.get("gap_acceptance") or {}
    require(source == "gap_acceptance" or not rule, "expert.demonstrations.gap_acceptance",
            f"is only read with expert.demonstrations.source=gap_acceptance (source is {source}); set it to {{}}")
    if source == "gap_acceptance":
        GapAcceptance.from_config(to_container(rule))
    only = ex.demonstrations.get("successful_only", False)
    require(isinstance(only, bool), "expert.demonstrations.successful_only", f"got {only!r}; it must be true or false")
    check_choice(ex.demonstrations.get("bc_scale", "fixed"), ("fixed", "q"), "expert.demonstrations.bc_scale")
    require(ex.demonstrations.get("bc_scale", "fixed") == "fixed" or ex["update"] == "fused",
            "expert.demonstrations.bc_scale", "bc_scale=q needs expert.update=fused (the path that returns |Q|)")
    target = ex.demonstrations.get("bc_target", "demonstrator")
    check_choice(target, ("demonstrator", "init_policy"), "expert.demonstrations.bc_target")
    require(target == "demonstrator" or (bc and ex.get("init_policy")), "expert.demonstrations.bc_target",
            "bc_target=init_policy anchors the actor to the warm start's own actions on the demonstration states; "
            "it needs expert.init_policy (a policy.pt) and expert.demonstrations.bc_weight > 0")
    decay = ex.demonstrations.get("bc_decay_updates", 0)
    require(isinstance(decay, int) and not isinstance(decay, bool) and decay >= 0,
            "expert.demonstrations.bc_decay_updates", f"got {decay!r}; it must be an integer >= 0 (0: fixed weight)")
    require(not bc or ex.demonstrations.episodes > 0, "expert.demonstrations.bc_weight",
            "a behaviour-cloning weight needs demonstrations: set expert.demonstrations.episodes > 0")
    ratio = ex.demonstrations.get("ratio", 0.0)
    require(isinstance(ratio, (int, float)) and not isinstance(ratio, bool) and 0 <= ratio < 1,
            "expert.demonstrations.ratio", f"got {ratio!r}; it must be a number in [0, 1) (RLPD's symmetric sampling: 0.5)")
    require(not ratio or ex.demonstrations.episodes > 0, "expert.demonstrations.ratio",
            "a demonstration share of the batch needs demonstrations: set expert.demonstrations.episodes > 0")
    noise = ex.get("actuator_noise") or {}
    unknown = sorted(set(noise) - {"std", "bias_std"})
    require(not unknown, "expert.actuator_noise", f"unknown field(s) {unknown}; it takes std and bias_std")
    for field_ in ("std", "bias_std"):
        v = noise.get(field_, 0.0)
        values = _noise_values(v)
        require(len(values) > 0 and all(isinstance(x, (int, float)) and not isinstance(x, bool) and x >= 0 for x in values),
                f"expert.actuator_noise.{field_}", f"got {v!r}; give a number >= 0 or one per action dimension (0: off)")
    ln = ex.get("critic_layer_norm", False)
    require(isinstance(ln, bool), "expert.critic_layer_norm", f"got {ln!r}; it must be true or false")
    require(ex.frames >= ex.warmup_frames, "expert.frames",
            f"{ex.frames} is less than expert.warmup_frames={ex.warmup_frames}; training would never start")
    require(ex.buffer_size >= ex.batch_size, "expert.buffer_size", f"{ex.buffer_size} < expert.batch_size={ex.batch_size}")
    require(isinstance(ex.utd_ratio, (int, float)) and ex.utd_ratio > 0, "expert.utd_ratio",
            f"got {ex.utd_ratio!r}; gradient updates per env frame must be > 0")
    hidden = list(ex.hidden)
    require(len(hidden) > 0 and all(isinstance(h, int) and h > 0 for h in hidden), "expert.hidden",
            f"got {hidden!r}; give a list of positive layer widths, e.g. [256, 256]")
    check_choice(ex.activation, ACTIVATIONS, "expert.activation")
    check_choice(ex["update"], UPDATES, "expert.update")
    for key in ("actor", "critic", "alpha"):
        lr = ex.lr.get(key)
        require(isinstance(lr, (int, float)) and lr > 0, f"expert.lr.{key}", f"got {lr!r}; it must be > 0")
    require(0 < ex.gamma <= 1, "expert.gamma", f"got {ex.gamma!r}; it must be in (0, 1]")
    require(0 < ex.tau <= 1, "expert.tau", f"got {ex.tau!r}; it must be in (0, 1]")
    require(ex.alpha_init > 0, "expert.alpha_init", f"got {ex.alpha_init!r}; it must be > 0")
    init = ex.get("init_policy")
    require(init is None or (isinstance(init, str) and Path(init).is_file()), "expert.init_policy",
            f"got {init!r}; give the path of an existing policy.pt (e.g. experts/<backend>/<scenario>/policy.pt) or null")
    cp = ex.get("critic_pretrain_updates", 0)
    require(isinstance(cp, int) and not isinstance(cp, bool) and cp >= 0, "expert.critic_pretrain_updates",
            f"got {cp!r}; it must be an integer >= 0")
    pt = ex.get("critic_pretrain_tau")
    require(pt is None or (isinstance(pt, (int, float)) and not isinstance(pt, bool) and 0 < pt <= 1),
            "expert.critic_pretrain_tau", f"got {pt!r}; it must be in (0, 1], or null (expert.tau)")
    te = ex.target_entropy
    require(te == "auto" or (isinstance(te, (int, float)) and not isinstance(te, bool)), "expert.target_entropy",
            f"got {te!r}; use auto (-|A|) or a number")


# ------------------------------------------------------------------------------------------- envs
def make_expert_env_factory(cfg: DictConfig, split: str = "train", seed: int | None = None, scenario: str | None = None):
    """The picklable env factory of the expert's task (:func:`mope.envs.factory.make_env_factory`)."""
    return make_env_factory(cfg, scenario, split=split, seed=seed)


def expert_identity(cfg: DictConfig, scenario: str | None = None) -> dict:
    """What determines an expert: task, env, seed and SAC settings (not the schedule keys)."""
    sac = {k: v for k, v in to_container(cfg.expert).items() if k not in SCHEDULE_KEYS}
    demos = sac.get("demonstrations") or {}
    if not demos.get("bc_weight"):
        demos.pop("bc_weight", None)  # off: the identity of runs from before the key existed
    for key, off in (("source", "scripted"), ("bc_decay_updates", 0), ("ratio", 0.0), ("policy", None),
                     ("successful_only", False), ("gap_acceptance", {}), ("bc_scale", "fixed"),
                     ("bc_target", "demonstrator")):  # defaults: older runs' identity
        if (demos.get(key) or off) == off:
            demos.pop(key, None)
    if demos.get("policy"):
        demos["policy"] = _file_identity(demos["policy"])
    if not actuator_noise_on(sac.get("actuator_noise")):
        sac.pop("actuator_noise", None)  # off: the identity of runs from before the key existed
    for key in ("init_policy", "critic_pretrain_updates", "critic_layer_norm", "critic_pretrain_tau"):  # off: the same identity as before the keys existed
        if not sac.get(key):
            sac.pop(key, None)
    if sac.get("init_policy"):
        sac["init_policy"] = _file_identity(sac["init_policy"])
    return {"scenario": scenario or cfg.scenario, "task": task_identity(cfg, scenario), "sac": sac, "seed": int(cfg.seed)}


def actuator_noise_on(noise: Any) -> bool:
    """Whether ``expert.actuator_noise`` perturbs anything (some std or bias_std above 0)."""
    if not noise:
        return False
    return any(float(x) > 0 for k in ("std", "bias_std") for x in _noise_values(noise.get(k, 0.0)))


def _noise_values(v: Any) -> list:
    """An ``expert.actuator_noise`` field as a list: one number, or one per action dimension."""
    return list(v) if isinstance(v, (list, tuple)) or OmegaConf.is_list(v) else [v]


def _file_identity(path: str) -> dict:
    """A policy file in an identity: its path and its content's sha256 (another file is another run)."""
    return {"path": path, "sha256": file_sha256(path)}


def _config_key(identity_key: str, cfg: DictConfig) -> str:
    """The config key a key of :func:`expert_identity` comes from (for error messages)."""
    for prefix, key in (("sac.", "expert."), ("task.env.", "env."), ("task.scenario.", f"scenarios.{cfg.scenario}."),
                        ("task.", "env.")):
        if identity_key.startswith(prefix):
            return key + identity_key[len(prefix):]
    return identity_key


# -------------------------------------------------------------------------------------- evaluation
@torch.no_grad()
def evaluate(policy, env, episodes: int, seed: int, max_steps: int) -> dict[str, float]:
    """Runs ``episodes`` deterministic episodes; the same ``seed`` gives the same episodes.

    Returns:
        ``eval/success``, ``eval/crash``, ``eval/out_of_road``, ``eval/return`` (means),
        ``eval/route_completion`` where the env reports it, and ``eval/length``.
    """
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    env.set_seed(seed)
    rows = []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            td = env.rollout(max_steps=max_steps, policy=policy, break_when_any_done=True).reshape(-1)
            last = td[-1].get("next")
            row = {k: float(last.get(k)) for k in ("success", "crash", "out_of_road")}
            row["return"] = float(td.get(("next", "reward")).sum())
            row["length"] = float(td.numel())
            if "route_completion" in last.keys():
                row["route_completion"] = float(last.get("route_completion"))
            rows.append(row)
    if not rows:
        return {}
    return {f"eval/{k}": sum(r[k] for r in rows) / len(rows) for k in rows[0]}


# ----------------------------------------------------------------------------------- building blocks
def make_replay_buffer(ex: Any):
    """A uniform ``TensorDictReplayBuffer`` on a ``LazyTensorStorage`` of ``expert.buffer_size``; its
    batch is ``expert.batch_size`` less the demonstrations' share (``demonstrations.ratio``)."""
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    batch = int(ex.batch_size) - demo_rows(ex)
    return TensorDictReplayBuffer(storage=LazyTensorStorage(int(ex.buffer_size)), batch_size=batch)


def demo_rows(ex: Any) -> int:
    """Rows of every batch drawn from the demonstration buffer (``demonstrations.ratio`` of it)."""
    return int(round(float(ex.demonstrations.get("ratio", 0.0)) * int(ex.batch_size)))


def make_collector(cfg: DictConfig, policy, total_frames: int, random_frames: int, seed: int):
    """``Collector`` (one env, in process) or ``MultiSyncCollector`` (one env per worker process)."""
    from torchrl.collectors import Collector, MultiSyncCollector

    ex = cfg.expert
    kw = dict(frames_per_batch=int(ex.frames_per_batch), total_frames=int(total_frames),
              init_random_frames=int(random_frames), auto_register_policy_transforms=False)
    factories = [train_env_factory(cfg, seed + 7919 * i) for i in range(int(ex.num_workers))]
    if len(factories) == 1:
        return Collector(factories[0], policy, **kw)
    return MultiSyncCollector(factories, policy, **kw)


def train_env_factory(cfg: DictConfig, seed: int):
    """The collector's env factory: the train env, through :class:`~mope.envs.actuator.ActuatorNoise`
    when ``expert.actuator_noise`` is on (its generator seeded from ``seed``)."""
    factory = make_expert_env_factory(cfg, "train", seed)
    noise = cfg.expert.get("actuator_noise")
    if not actuator_noise_on(noise):
        return factory
    from mope.envs.actuator import ActuatorNoiseFactory

    noise = to_container(noise)
    return ActuatorNoiseFactory(factory, std=noise.get("std", 0.0), bias_std=noise.get("bias_std", 0.0),
                                seed=seed + ACTUATOR_SEED_OFFSET)


def env_specs(cfg: DictConfig) -> tuple[int, Any]:
    """``(obs_dim, action_spec)`` read from a freshly built train env (closed again, so that
    MetaDrive's one-engine-per-process rule still lets this process build the collector's env)."""
    env = make_expert_env_factory(cfg, "train", 0)()
    try:
        return int(env.observation_spec["observation"].shape[-1]), env.action_spec.clone()
    finally:
        env.close()


def select_batch(batch: TensorDictBase) -> TensorDictBase:
    """The keys an update reads, flattened to one batch dimension."""
    return batch.reshape(-1).select(*BATCH_KEYS)


def warm_start_actor(actor, path: str, obs_dim: int, hidden: list[int]) -> None:
    """Copies the actor weights of the policy file ``path`` into ``actor`` (``expert.init_policy``)."""
    from mope.experts.checkpoint import load_policy

    _, info = load_policy(path)
    if info["obs_dim"] != obs_dim or list(info["hidden"]) != list(hidden):
        raise ConfigError(f"config key `expert.init_policy`: {path} has obs_dim {info['obs_dim']} and hidden "
                          f"{info['hidden']}, this run {obs_dim} and {hidden}; set expert.hidden={info['hidden']} "
                          "or choose a policy of this task")
    actor.load_state_dict(info["actor"])


# -------------------------------------------------------------------------------------------- stage
class _Means:
    """Running means of scalar tensors between two log lines."""

    def __init__(self):
        self.sums: dict[str, float] = {}
        self.n = 0

    def add(self, values: dict[str, torch.Tensor]) -> None:
        for k, v in values.items():
            self.sums[k] = self.sums.get(k, 0.0) + float(v)
        self.n += 1

    def pop(self) -> dict[str, float]:
        out = {k: v / self.n for k, v in self.sums.items()} if self.n else {}
        self.sums, self.n = {}, 0
        return out


class ExpertTraining:
    """One SAC expert's run, in named steps: build the networks (``__init__``), :meth:`resume` from
    the checkpoint, :meth:`seed_demonstrations`, then :meth:`train` (collect → replay → updates →
    log / evaluate / checkpoint per batch) and :meth:`finish`. :func:`train_expert` runs them in order.

    Args:
        cfg: the composed top-level config (``expert``, ``env``, ``scenarios``, ``scenario``, ``seed``).
        run_dir: Hydra's run folder (a pointer to the expert folder is written there).
    """

    def __init__(self, cfg: DictConfig, run_dir: Path) -> None:
        ex = self.ex = cfg.expert
        check_expert_config(ex)
        self.cfg, self.run_dir = cfg, Path(run_dir)
        self.out_dir = Path(ex.out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.identity = expert_identity(cfg)
        self.ident_hash = config_hash(self.identity)
        self.seed = int(cfg.seed)

        self.obs_dim, self.action_spec = env_specs(cfg)
        self.actor = make_actor(self.obs_dim, self.action_spec, list(ex.hidden), ex.activation)
        if ex.get("init_policy"):
            warm_start_actor(self.actor, ex.init_policy, self.obs_dim, list(ex.hidden))
        qvalue = make_qvalue(self.obs_dim, int(self.action_spec.shape[-1]), list(ex.hidden), ex.activation,
                             layer_norm=bool(ex.get("critic_layer_norm", False)))
        self.loss, target_updater = make_loss(self.actor, qvalue, self.action_spec, ex)
        self.optimizer = make_optimizer(self.loss, ex)
        self.updater = SACUpdater(self.loss, self.actor, target_updater, self.optimizer, ex["update"])
        self.rb = make_replay_buffer(ex)

        self.counters = dict(frames=0, updates=0, episodes=0, utd_carry=0.0, pending_updates=0,
                             next_eval=int(ex.eval.every_frames), next_checkpoint=int(ex.checkpoint_every_frames),
                             next_log=int(ex.log_every_frames))
        self.window: deque = deque(maxlen=int(ex.train_window))
        self.eval_history: list[dict] = []
        self.rng_state = None
        self.saved: dict | None = None
        self.ckpt_dir = self.out_dir / "checkpoint"
        self.logger = None
        self.means = _Means()
        self.total = int(ex.frames)
        self.cap = episode_cap(cfg)
        self.eval_env = None
        self.critic_pretrain = int(ex.get("critic_pretrain_updates", 0))
        #: Target-critic rate while only the critics learn (null: expert.tau). With tau = 0.005 the
        #: value of a 200-step episode propagates back slowly: the polish runs' |Q| was still rising
        #: after 40k pre-training updates.
        pt = ex.get("critic_pretrain_tau")
        self.taus = (float(ex.tau) if pt is None else float(pt), float(ex.tau))
        self.bc_weight = float(ex.demonstrations.get("bc_weight", 0.0))
        self.bc_decay = int(ex.demonstrations.get("bc_decay_updates", 0))
        #: RLPD's symmetric sampling: this share of every batch comes from the demonstrations, which
        #: stay in their own buffer for the whole run (0: they are ordinary replay data and age out).
        self.demo_ratio = float(ex.demonstrations.get("ratio", 0.0))
        self.yield_rule = (GapAcceptance.from_config(to_container(ex.demonstrations.get("gap_acceptance") or {}))
                           if ex.demonstrations.get("source", "scripted") == "gap_acceptance" else None)
        self.demos: TensorDictBase | None = None
        self.demo_gen: torch.Generator | None = None
        #: With a warm start and demonstrations: a fixed sample of demonstration states and the warm
        #: start's deterministic actions on them, so every log line says how far the actor has moved
        #: from where it started (``train/drift_abs``, ``train/drift_<i>``: mean |change| and mean
        #: signed change of action dimension i).
        self.drift_obs: torch.Tensor | None = None
        self.drift_ref: torch.Tensor | None = None
        #: ``expert.actor_ema``: the moving average of the actor's parameters (Polyak averaging of the
        #: policy), stepped after every update that moves the actor, with the warm-up decay
        #: of ``continual.ema_decay`` (:class:`~mope.modules.averaging.ParameterEMA`). Started by :meth:`start_ema`.
        ema = ex.get("actor_ema")
        self.ema_decay = None if ema is None else float(ema)
        self.ema: ParameterEMA | None = None
        self.ema_saved: dict | None = None  # the checkpoint's average, loaded by start_ema
        self.ema_history: list[dict] = []

    # --- start ----------------------------------------------------------------------------
    def resume(self) -> None:
        """Restores networks, optimiser, replay buffer, counters and RNG from ``checkpoint/``, if
        there is one of this very expert (else a :class:`ConfigError` names the changed keys)."""
        recover_published(self.ckpt_dir)
        if not (self.ckpt_dir / STATE_FILE).is_file():
            return
        state = torch.load(self.ckpt_dir / STATE_FILE, map_location="cpu", weights_only=True)
        if state["identity_hash"] != self.ident_hash:
            changed = [_config_key(k, self.cfg) for k in changed_keys(json.loads(state["identity"]), self.identity)]
            raise ConfigError(
                f"config key `expert.out_dir`: {self.out_dir} holds a checkpoint of a different expert "
                f"(changed: {', '.join(changed)}); set expert.out_dir to a new folder, restore those values, "
                f"or delete {self.ckpt_dir} to start over")
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        load_buffer(self.rb, self.ckpt_dir / "buffer")  # tensors only (weights_only); never unpickles
        self.counters.update({k: state["counters"][k] for k in self.counters})
        self.window.extend(tuple(r) for r in state["window"])
        self.eval_history = json.loads(state["eval_history"])
        self.rng_state = state["torch_rng"]
        self.saved = state
        if self.ema_decay is not None and "actor_ema" in state:
            self.ema_saved = state["actor_ema"]
            self.ema_history = json.loads(self.ema_saved["history"])
        print(f"resuming the {self.cfg.scenario} expert from {self.ckpt_dir} at {self.counters['frames']} frames")

    def seed_demonstrations(self) -> None:
        """Scripted (or ``init_policy``) demonstrations into the replay buffer on a fresh run, and
        as the BC term's pairs when ``expert.demonstrations.bc_weight`` > 0. The same seed drives
        the same episodes, so a resumed run rebuilds the BC pairs exactly."""
        ex = self.ex
        episodes = int(ex.demonstrations.episodes)
        if episodes <= 0 or not (self.rng_state is None or self.bc_weight > 0 or self.demo_ratio > 0):
            return
        source = ex.demonstrations.get("source", "scripted")
        by_actor = source not in ("scripted", "gap_acceptance")
        demos, stats = scripted_demonstrations(
            self.cfg, episodes, self.seed + DEMO_SEED_OFFSET,
            policy_path={"init_policy": ex.get("init_policy"), "policy": ex.demonstrations.get("policy")}.get(source),
            successful_only=bool(ex.demonstrations.get("successful_only", False)),
            gap_acceptance=self.yield_rule)
        kept = stats["kept_episodes"]
        if self.demo_ratio > 0:
            self.demos = demos.select(*BATCH_KEYS)
            self.demo_gen = torch.Generator().manual_seed(self.seed + 11)
            if self.saved is not None and self.saved.get("demo_rng") is not None:
                self.demo_gen.set_state(self.saved["demo_rng"])
            print(f"demonstration buffer: {stats['frames']} {'actor' if by_actor else 'scripted'} frames "
                  f"({kept} of {episodes} episodes kept, success {stats['success']:.2f}), "
                  f"{self.demo_ratio:.0%} of every batch")
        elif self.rng_state is None:
            self.rb.extend(demos)
            print(f"replay buffer seeded with {stats['frames']} {'actor' if by_actor else 'scripted'} frames "
                  f"({kept} of {episodes} episodes kept, success {stats['success']:.2f})")
        if ex.get("init_policy"):
            self.set_drift_reference(demos.get("observation"), str(ex.init_policy))
        if self.bc_weight > 0:
            labels = demos.get("action")
            if ex.demonstrations.get("bc_target", "demonstrator") == "init_policy":
                labels = self.warm_start_actions(demos.get("observation"), str(ex.init_policy))
            self.updater.set_demonstrations(demos.get("observation"), labels, self.bc_weight,
                                            int(ex.batch_size), self.seed + 7,
                                            scale=str(ex.demonstrations.get("bc_scale", "fixed")))
            if self.rng_state is not None:
                self.updater.load_bc_state(self.saved.get("bc_rng"))

    @staticmethod
    def warm_start_actions(observation: torch.Tensor, init_policy: str) -> torch.Tensor:
        """``init_policy``'s deterministic actions on ``observation`` (read from the file, so that a
        resumed run gets the same ones)."""
        from mope.experts.checkpoint import load_policy
        from mope.experts.sac import ActorHead

        start, _ = load_policy(init_policy)
        with torch.no_grad():
            return ActorHead(start).deterministic_action(observation.float())

    def set_drift_reference(self, observation: torch.Tensor, init_policy: str, n: int = 2048) -> None:
        """Keeps ``n`` demonstration states (a seeded draw) and ``init_policy``'s deterministic
        actions on them (read from the file, so a resumed run measures from the same start; a
        resume rebuilds the demonstrations, and with them this reference, only where the run keeps
        them: ``bc_weight`` or ``ratio`` > 0)."""
        gen = torch.Generator().manual_seed(self.seed + 13)
        idx = torch.randperm(observation.shape[0], generator=gen)[:n]
        self.drift_obs = observation[idx].float()
        self.drift_ref = self.warm_start_actions(self.drift_obs, init_policy)

    def drift(self) -> dict[str, float]:
        """How far the actor's deterministic actions have moved from the warm start's (empty
        without a reference)."""
        if self.drift_ref is None:
            return {}
        with torch.no_grad():
            d = self.updater.head.deterministic_action(self.drift_obs) - self.drift_ref
        return {"train/drift_abs": float(d.abs().mean()), **{f"train/drift_{i}": float(d[:, i].mean())
                                                            for i in range(d.shape[-1])}}

    # --- outputs --------------------------------------------------------------------------
    def log(self, values: dict[str, float], step: int) -> None:
        if self.logger is not None:
            for k, v in values.items():
                self.logger.log_scalar(k, v, step=step)

    def save_checkpoint(self, pending: int) -> None:
        """Writes ``checkpoint/`` (as ``checkpoint.tmp/``, renamed into place) and ``policy.pt``;
        ``pending``: the updates due for the batch just stored, run first on resume."""
        tmp = self.out_dir / "checkpoint.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        save_buffer(self.rb, tmp / "buffer")
        atomic_torch_save({
            "identity_hash": self.ident_hash, "identity": json.dumps(self.identity, sort_keys=True),
            "loss": self.loss.state_dict(), "optimizer": self.optimizer.state_dict(),
            "counters": {**self.counters, "pending_updates": int(pending)}, "window": [list(r) for r in self.window],
            "eval_history": json.dumps(self.eval_history), "torch_rng": torch.get_rng_state(),
            **({"bc_rng": self.updater.bc_state()} if self.updater.bc is not None else {}),
            **({"demo_rng": self.demo_gen.get_state()} if self.demo_gen is not None else {}),
            **({"actor_ema": {**self.ema.state_dict(), "history": json.dumps(self.ema_history)}}
               if self.ema is not None else {}),
        }, tmp / STATE_FILE)
        publish_dir(tmp, self.ckpt_dir)
        self.write_policy()
        if self.ema is not None:
            self.write_ema_policy("policy_ema.pt")

    def write_policy(self, name: str = "policy.pt", metrics: dict | None = None, actor=None) -> None:
        """The actor (or ``actor``, e.g. :meth:`ema_actor`) as a small policy file ``out_dir/name``
        (with its evaluation, if any)."""
        history = self.eval_history
        if actor is None and metrics is None and history and history[-1]["frames"] == self.counters["frames"]:
            metrics = history[-1]  # only an evaluation of this very actor
        save_policy(self.out_dir / name, self.actor if actor is None else actor, obs_dim=self.obs_dim,
                    action_low=self.action_spec.space.low,
                    action_high=self.action_spec.space.high, hidden=list(self.ex.hidden), activation=self.ex.activation,
                    config=self.identity, frames=self.counters["frames"], eval_metrics=metrics)

    # --- learning -------------------------------------------------------------------------
    def run_updates(self, n: int) -> None:
        """``n`` SAC updates (critic only during ``critic_pretrain_updates``, with target rate
        ``critic_pretrain_tau``; the BC weight decays)."""
        for _ in range(n):
            self.updater.critic_only = self.counters["updates"] < self.critic_pretrain
            self.updater.target_updater.eps = 1.0 - self.taus[0 if self.updater.critic_only else 1]
            if self.updater.bc is not None and self.bc_decay > 0:
                done = max(0, self.counters["updates"] - self.critic_pretrain)
                self.updater.bc["weight"] = self.bc_weight * max(0.0, 1.0 - done / self.bc_decay)
            self.means.add(self.updater.update(self.sample_batch()))
            self.counters["updates"] += 1
            if self.ema is not None and not self.updater.critic_only:
                self.ema.update()

    # --- the actor's moving average ---------------------------------------------------------
    def start_ema(self) -> None:
        """With ``expert.actor_ema``: the average starts as a copy of the actor (unless the checkpoint held one)."""
        if self.ema_decay is not None and self.ema is None:
            self.ema = ParameterEMA(self.actor.parameters(), self.ema_decay)
            if self.ema_saved is not None:
                self.ema.load_state_dict(self.ema_saved)

    def write_ema_policy(self, name: str, actor=None) -> None:
        """The moving average as a policy file, with its evaluation when it was evaluated at this frame count."""
        history = self.ema_history
        metrics = history[-1] if history and history[-1]["frames"] == self.counters["frames"] else None
        self.write_policy(name, metrics, actor=self.ema_actor() if actor is None else actor)

    def ema_actor(self):
        """A new actor module holding the moving average's weights (the live actor is untouched)."""
        ex = self.ex
        with torch.random.fork_rng(devices=[]):  # its random init must not move training's RNG stream
            actor = make_actor(self.obs_dim, self.action_spec, list(ex.hidden), ex.activation)
        self.ema.copy_to(actor.parameters())
        return actor

    def sample_batch(self) -> TensorDictBase:
        """A replay batch; with ``expert.demonstrations.ratio`` > 0, that share of it drawn
        uniformly from the demonstrations and the rest from the online buffer."""
        if self.demos is None:
            return self.rb.sample()
        idx = torch.randint(self.demos.shape[0], (demo_rows(self.ex),), generator=self.demo_gen)
        return torch.cat([self.rb.sample().select(*BATCH_KEYS), self.demos[idx]], 0)

    def run_eval(self) -> None:
        """Held-out evaluation of the actor; keeps ``policy_best.pt`` and a snapshot per evaluation."""
        from tqdm.auto import tqdm

        if self.eval_env is None:
            return
        ex, history = self.ex, self.eval_history
        metrics = evaluate(self.actor, self.eval_env, int(ex.eval.episodes), self.seed, self.cap)
        history.append({"frames": self.counters["frames"], **metrics})
        self.log(metrics, self.counters["frames"])
        # SAC's held-out success swings between evaluations: keep the best actor so far as well
        # (policy_best.pt; ties go to the higher return, then to the later one).
        # A run resumed from before this file existed starts it at its next evaluation.
        key = lambda h: (h.get("eval/success", 0.0), h.get("eval/return", 0.0))  # noqa: E731
        best = self.out_dir / "policy_best.pt"
        if not best.is_file() or all(key(history[-1]) >= key(h) for h in history):
            self.write_policy(best.name, history[-1])
        frames = self.counters["frames"]
        if ex.eval.get("keep_snapshots", True):
            # A few evaluation episodes cannot rank actors reliably: every evaluated actor is kept
            # (~0.5 MB each) so that `stage=expert_select` can rank them on many episodes.
            self.write_policy(f"snapshots/policy_{frames:08d}.pt", history[-1])
        tqdm.write(f"[{self.cfg.scenario}] frames {frames}: " + ", ".join(f"{k} {v:.3f}" for k, v in metrics.items()))
        if self.ema is not None:
            actor, ema_metrics = self.ema_actor(), {}
            if ex.eval.get("ema", True):
                ema_metrics = evaluate(actor, self.eval_env, int(ex.eval.episodes), self.seed, self.cap)
                self.ema_history.append({"frames": frames, **ema_metrics})
                self.log({k.replace("eval/", "eval_ema/", 1): v for k, v in ema_metrics.items()}, frames)
                tqdm.write(f"[{self.cfg.scenario}] frames {frames}, actor average: "
                           + ", ".join(f"{k} {v:.3f}" for k, v in ema_metrics.items()))
            self.write_ema_policy("policy_ema.pt", actor)
            if ex.eval.get("keep_snapshots", True):
                self.write_ema_policy(f"snapshots_ema/policy_{frames:08d}.pt", actor)

    def store_batch(self, batch: TensorDictBase) -> int:
        """Puts a collected batch into the replay buffer and the episode window; returns the
        number of updates it earns (``utd_ratio`` per frame, after the warm-up)."""
        ex, counters = self.ex, self.counters
        n = batch.numel()
        counters["frames"] += n
        self.rb.extend(select_batch(batch))
        nxt = batch.get("next").reshape(-1)
        done = nxt.get("done").reshape(-1)
        for i in done.nonzero().flatten().tolist():
            self.window.append((float(nxt.get("episode_reward")[i].reshape(-1)[0]), float(nxt.get("success")[i])))
            counters["episodes"] += 1
        n_updates = 0
        if counters["frames"] >= int(ex.warmup_frames) and len(self.rb) >= int(ex.batch_size):
            counters["utd_carry"] += float(ex.utd_ratio) * n
            n_updates = int(counters["utd_carry"])
            counters["utd_carry"] -= n_updates
        return n_updates

    def log_training(self, start_frames: int, t0: float, bar) -> None:
        """The ``train/*`` means since the last log line, to the logger and the progress bar."""
        stats = {f"train/{k}": v for k, v in self.means.pop().items()}
        if self.window:
            stats["train/return"] = sum(r for r, _ in self.window) / len(self.window)
            stats["train/success"] = sum(s for _, s in self.window) / len(self.window)
        stats["train/fps"] = (self.counters["frames"] - start_frames) / (time.perf_counter() - t0)
        stats["train/episodes"] = self.counters["episodes"]
        stats.update(self.drift())
        self.log(stats, self.counters["frames"])
        bar.set_postfix({k.split("/")[1]: round(v, 3) for k, v in stats.items()
                         if k in ("train/return", "train/success", "train/alpha", "train/fps")})

    def train(self) -> None:
        """Collects and learns up to ``expert.frames``, then evaluates and checkpoints the end."""
        from tqdm.auto import tqdm

        ex, counters = self.ex, self.counters
        start_frames = counters["frames"]
        self.eval_env = make_isolated_env(self.cfg, "eval", self.seed) if int(ex.eval.episodes) > 0 else None
        random_frames = 0 if ex.get("init_policy") else max(0, int(ex.warmup_frames) - start_frames)
        collector = make_collector(self.cfg, self.actor, self.total - start_frames, random_frames,
                                   self.seed + start_frames)
        if self.rng_state is not None:
            torch.set_rng_state(self.rng_state)
        self.start_ema()
        t0 = time.perf_counter()
        bar = tqdm(total=self.total, initial=start_frames, desc=f"expert {self.cfg.scenario}", unit="frame",
                   disable=not ex.progress_bar, dynamic_ncols=True,
                   mininterval=0.1 if sys.stderr.isatty() else 30.0)  # a log file gets a line every 30 s

        def after_updates() -> None:  # what follows a batch's updates: the log and evaluation due
            if counters["frames"] >= counters["next_log"]:
                counters["next_log"] += int(ex.log_every_frames)
                self.log_training(start_frames, t0, bar)
            if counters["frames"] >= counters["next_eval"]:
                counters["next_eval"] += int(ex.eval.every_frames)
                self.run_eval()

        try:
            if counters["pending_updates"]:
                # Resumed from a checkpoint taken between a batch and its updates: finish that batch as the
                # uninterrupted run did, updates then the log and evaluation due at its frame count, so that
                # evaluations fall on the same frames and draw from the same RNG state.
                pending, counters["pending_updates"] = counters["pending_updates"], 0
                self.run_updates(pending)
                after_updates()
            for batch in collector:
                n_updates = self.store_batch(batch)
                if counters["frames"] >= counters["next_checkpoint"]:
                    counters["next_checkpoint"] += int(ex.checkpoint_every_frames)
                    self.save_checkpoint(pending=n_updates)
                self.run_updates(n_updates)
                collector.update_policy_weights_()
                bar.update(batch.numel())
                after_updates()
                if counters["frames"] >= self.total:
                    break
            if not self.eval_history or self.eval_history[-1]["frames"] != counters["frames"]:
                self.run_eval()
            self.save_checkpoint(pending=0)
        finally:
            bar.close()
            collector.shutdown()
            if self.eval_env is not None and not self.eval_env.is_closed:
                self.eval_env.close()

    def finish(self) -> dict:
        """Writes ``expert.json`` into the run folder; returns its record."""
        if self.counters["frames"] >= self.total and not (self.out_dir / "policy.pt").is_file():
            self.write_policy()
        result = {"out_dir": str(self.out_dir), "frames": self.counters["frames"], "updates": self.counters["updates"],
                  "eval": self.eval_history[-1] if self.eval_history else {}}
        if self.ema_history:
            result["eval_ema"] = self.ema_history[-1]
        atomic_write_text(self.run_dir / "expert.json", json.dumps(result, indent=2))
        return result


def train_expert(cfg: DictConfig, run_dir: Path) -> dict:
    """Trains (or resumes) the SAC expert of ``cfg.scenario`` on ``cfg.env``.

    Args:
        cfg: the composed top-level config (``expert``, ``env``, ``scenarios``, ``scenario``, ``seed``).
        run_dir: Hydra's run folder (a pointer to the expert folder is written there).

    Returns:
        ``{"out_dir", "frames", "updates", "eval"}`` with the latest evaluation.
    """
    from mope.logging import make_logger

    run = ExpertTraining(cfg, run_dir)
    run.resume()
    run.logger = make_logger(cfg, run.out_dir, exp_name="logs")
    run.seed_demonstrations()
    if run.counters["frames"] < run.total:
        run.train()
    return run.finish()
