"""``stage=continual``: the continual-learning loop of Algorithm 1, for every method.

For each task of the stream (``tasks.order``): build W̃_i (the task's expert dataset and the
reservoir of earlier tasks' data), let the method grow / prepare the policy, train it, then
evaluate it closed-loop on every evaluation scenario over held-out seeds. The success matrix
``R[t, j]`` (success on scenario j after task t) and the crash / out-of-road matrices are written
after every task; the policy and the method's state are checkpointed per task, so running the same
command again resumes at the first unfinished task. A checkpoint (``checkpoints/task_<t>.pt``) holds
only tensors and plain data (loaded with ``weights_only=True``: a planted file cannot run code) and
the results record of its task, from which a resume rebuilds ``results.json``.

The recipe, in order: ``make_datasets`` (:mod:`mope.stream_steps`) → ``make_policy`` →
``make_method`` → ``make_replay`` (:mod:`mope.stream_state`) → the episode runner, then the task loop
of :func:`run_continual` in named steps: :func:`prepare` (folders, identity, resume), per task
:func:`train_task`, :func:`evaluate_task` and :func:`write_task`, and :func:`finish`. The record,
the identity check and the checkpoint files are the stream core's (:mod:`mope.results`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from omegaconf import DictConfig
from tensordict import TensorDict

from mope.cl_baselines.train import LR_SCHEDULES
from mope.config import check_choice, protocol_name, require, to_container
from mope.dagger import check_dagger_config, dagger_path, load_rows, make_aggregator, save_rows
from mope.envs.scenarios import ScenarioSpec, scenario_from_config
from mope.errors import CheckpointError
from mope.eval import EpisodeRunner
from mope.io import atomic_write_text
from mope.metrics import cl_metrics, format_matrix, matrix_csv
from mope.results import (CHECKPOINTS_DIR, OUTCOMES, RESULTS_FILE, Checkpoints, Results, check_same_run,
                          dataset_keys, learner_identity, load_checkpoint, matrix_array, matrix_rows, output_dir,
                          read_results)
from mope.seeding import seeded
from mope.stream_state import (make_method, make_policy, make_replay, policy_state, replay_state, restore_data_state,
                               restore_policy)
from mope.stream_steps import (PolicyActor, episode_cost, evaluate, learn_task, make_datasets, make_split_datasets,
                               measured)

# The loop's steps, plus the recipe parts and metric helpers it uses, still importable from here
# (mope.report.stats reads cl_metrics through this module).
__all__ = ["TEST_TIME_KEYS", "ContinualRun", "PolicyActor", "check_continual_config", "cl_metrics", "continual_identity",
           "eval_episodes", "evaluate", "evaluate_initial", "evaluate_task", "finish", "format_matrix", "learn_task",
           "make_datasets", "make_method", "make_policy", "make_replay", "prepare", "resume", "run_continual",
           "trained_source", "train_task", "training_identity", "write_task"]


# ----------------------------------------------------------------------------------- the config
def check_continual_config(cfg: DictConfig) -> None:
    """Validates ``tasks`` and ``continual``; raises :class:`ConfigError` naming the key."""
    order = cfg.tasks.order
    require(order is not None and len(order) > 0, "tasks.order", "give at least one scenario name")
    for name in order:
        check_choice(name, list(cfg.scenarios.keys()), "tasks.order")
    require(len(set(order)) == len(order), "tasks.order", f"{list(order)} repeats a scenario")
    c = cfg.continual
    for key in ("steps_per_task", "batch_size"):
        v = c[key]
        require(isinstance(v, int) and v > 0, f"continual.{key}", f"got {v!r}; it must be a positive integer")
    require(isinstance(c.log_every, int) and not isinstance(c.log_every, bool) and c.log_every > 0,
            "continual.log_every", f"got {c.log_every!r}; it must be a positive integer (steps between two log lines)")
    number = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)  # noqa: E731
    require(number(c.lr) and c.lr > 0, "continual.lr", f"got {c.lr!r}; it must be a number > 0")
    require(number(c.weight_decay) and c.weight_decay >= 0, "continual.weight_decay",
            f"got {c.weight_decay!r}; it must be a number >= 0")
    require(c.grad_clip is None or (number(c.grad_clip) and c.grad_clip > 0), "continual.grad_clip",
            f"got {c.grad_clip!r}; it must be a number > 0 (the largest gradient norm) or null (no clipping)")
    ema = c.get("ema_decay")
    require(ema is None or (number(ema) and 0 < ema < 1), "continual.ema_decay",
            f"got {ema!r}; it must be in (0, 1) (e.g. 0.999: Polyak averaging of the weights) or null (off)")
    require(ema is None or not c.validation.keep_best, "continual.ema_decay",
            "and continual.validation.keep_best both choose the final weights of a task; set one of them")
    check_choice(c.lr_schedule, LR_SCHEDULES, "continual.lr_schedule")
    require(number(c.lr_final_ratio) and 0 <= c.lr_final_ratio <= 1, "continual.lr_final_ratio",
            f"got {c.lr_final_ratio!r}; it must be a number in [0, 1] (the last rate / continual.lr)")
    check_dagger_config(c.dagger)
    v = c.validation
    require(number(v.fraction) and 0 <= v.fraction < 1, "continual.validation.fraction",
            f"got {v.fraction!r}; it must be in [0, 1) (the share of each dataset's episodes held out; 0: none)")
    require(isinstance(v.every, int) and not isinstance(v.every, bool) and v.every > 0, "continual.validation.every",
            f"got {v.every!r}; it must be a positive integer (steps between two validations)")
    check_choice(v.tasks, ("current", "seen"), "continual.validation.tasks")
    require(not v.keep_best or v.fraction > 0, "continual.validation.keep_best",
            "needs held-out data: set continual.validation.fraction > 0 too")
    require(isinstance(c.eval.episodes, int) and c.eval.episodes >= 0, "continual.eval.episodes",
            f"got {c.eval.episodes!r}; it must be an integer >= 0")
    require(isinstance(c.eval.num_workers, int) and not isinstance(c.eval.num_workers, bool) and c.eval.num_workers >= 0,
            "continual.eval.num_workers", f"got {c.eval.num_workers!r}; it must be an integer >= 0 (0: in this process)")
    for name in c.eval.scenarios or []:
        check_choice(name, list(cfg.scenarios.keys()), "continual.eval.scenarios")
    final = c.eval.get("final_episodes")
    require(final is None or (isinstance(final, int) and not isinstance(final, bool) and final >= 0),
            "continual.eval.final_episodes", f"got {final!r}; it must be null (= continual.eval.episodes) or an integer >= 0")
    for name in c.eval.scenarios or order:
        spec = scenario_from_config(cfg, name)
        offset = c.eval.get("offset", 0)
        require(isinstance(offset, int) and not isinstance(offset, bool) and offset >= 0, "continual.eval.offset",
                f"got {offset!r}; it must be an integer >= 0")
        for key, n in (("episodes", c.eval.episodes), ("final_episodes", final or 0)):
            require(offset + n <= spec.eval_seeds.num, f"continual.eval.{key}",
                    f"{n} episodes from held-out seed {offset} asked but scenarios.{name}.eval_seeds holds {spec.eval_seeds.num}")


def eval_episodes(c: DictConfig, last: bool) -> int:
    """Episodes per scenario of the evaluation after a task (``continual.eval.final_episodes`` for the last)."""
    final = c.eval.get("final_episodes")
    return int(final) if last and final is not None else int(c.eval.episodes)


def continual_identity(cfg: DictConfig) -> dict[str, Any]:
    """What decides a scenario-adaptation run's results: the stream, the evaluation scenarios, the
    learner (:func:`mope.results.learner_identity`), each task's dataset (its key: the dataset
    settings, scenario, env and expert), the env and the seed."""
    c = cfg.continual
    return {"tasks": list(cfg.tasks.order), "eval": list(c.eval.scenarios or cfg.tasks.order),
            **learner_identity(cfg), "datasets": dataset_keys(cfg, cfg.tasks.order),
            "env": to_container(cfg.env), "seed": int(cfg.seed)}


#: The config keys that act only at test time, per identity section: a run with
#: ``continual.trained_from`` takes its weights from a run that differs from it in these alone (and in
#: the scenarios it evaluates, the identity's ``eval``). ``continual.eval`` is the evaluation itself.
TEST_TIME_KEYS: dict[str, tuple[str, ...]] = {
    "policy": ("route_threshold",),
    "method": ("head_selection", "bandit_lr", "bandit_decay", "bandit_epsilon", "bandit_window"),
    "continual": ("eval", "trained_from"),
}


def training_identity(identity: dict[str, Any]) -> dict[str, Any]:
    """``identity`` (:func:`continual_identity`) without the :data:`TEST_TIME_KEYS` and the evaluated
    scenarios: what decides the trained weights."""
    out = {k: v for k, v in json.loads(json.dumps(identity)).items() if k != "eval"}
    for section, keys in TEST_TIME_KEYS.items():
        if isinstance(out.get(section), dict):
            out[section] = {k: v for k, v in out[section].items() if k not in keys}
    return out


def _differing_keys(a: dict, b: dict, prefix: str = "") -> list[str]:
    keys = []
    for k in sorted(set(a) | set(b)):
        x, y = a.get(k), b.get(k)
        if isinstance(x, dict) and isinstance(y, dict):
            keys += _differing_keys(x, y, f"{prefix}{k}.")
        elif x != y:
            keys.append(f"{prefix}{k}")
    return keys


def trained_source(cfg: DictConfig, out: Path, identity: dict[str, Any]) -> tuple[Path, dict] | None:
    """``continual.trained_from``: the result folder whose checkpoints give this run's weights, and
    its record; ``None`` when the run trains.

    Raises:
        ConfigError: naming ``continual.trained_from`` when the folder has no results record, is this
            run's own folder, or was trained with a config that differs beyond :data:`TEST_TIME_KEYS`
            (the message lists the keys).
    """
    src = cfg.continual.get("trained_from")
    if not src:
        return None
    path = Path(str(src))
    require(path.resolve() != out.resolve(), "continual.trained_from",
            f"{path} is this run's own folder (continual.out_dir); give another run's folder, or null to train")
    record = read_results(path / RESULTS_FILE)
    require(record is not None, "continual.trained_from",
            f"{path} has no {RESULTS_FILE}; give the result folder (continual.out_dir) of a run that has trained")
    differ = _differing_keys(training_identity(record.get("identity") or {}), training_identity(identity))
    require(not differ, "continual.trained_from",
            f"{path} was trained with another config (differs in: {', '.join(differ)}); only the test-time keys "
            f"({', '.join(f'{s}.{k}' for s, ks in TEST_TIME_KEYS.items() for k in ks)}) may differ")
    return path, record


# ------------------------------------------------------------------------------------- the loop
@dataclass
class ContinualRun:
    """One run of the task loop: where it writes, the learner, and the records built task by task.

    ``mats`` holds one ``[tasks, eval scenarios]`` matrix per outcome of :data:`mope.results.OUTCOMES`
    (``nan``: not evaluated yet); ``step0`` counts the training steps so far (the logger's x axis).
    """

    cfg: DictConfig
    out: Path
    checkpoints: Checkpoints
    identity: dict[str, Any]
    tasks: list[str]
    eval_names: list[str]
    specs: list[ScenarioSpec]
    start: int
    backend: str
    env_cfg: dict[str, Any]
    datasets: list[TensorDict]
    held_out: list[TensorDict]
    obs_dim: int
    action_dim: int
    policy: Any
    method: Any
    replay: Any
    logger: Any
    mats: dict[str, np.ndarray]
    gates: dict[str, list] = field(default_factory=dict)
    R_init: np.ndarray | None = None
    task_stats: list[dict] = field(default_factory=list)
    #: Per task, the expert its dataset came from (:func:`mope.experts.datasets.expert_record`).
    experts: dict[str, dict] = field(default_factory=dict)
    step0: int = 0
    #: The initial evaluation's cost (:func:`measured`), added to task 0's ``task_stats`` row.
    initial_cost: dict[str, float] = field(default_factory=dict)
    #: ``continual.trained_from`` (:func:`trained_source`): the folder whose checkpoints give the
    #: weights of every task, and its record; ``None``: the run trains.
    source: tuple[Path, dict] | None = None

    def results(self, complete: bool) -> Results:
        """The results record of the run as it stands (``complete``: the stream is done)."""
        cfg, c = self.cfg, self.cfg.continual
        return Results(
            complete=complete, method=cfg.method.name, label=str(cfg.get("label") or cfg.method.name),
            final_eval_episodes=eval_episodes(c, last=True), eval_offset=int(c.eval.get("offset", 0)),
            policy=cfg.policy.name, seed=int(cfg.seed), backend=self.backend, tasks=self.tasks,
            task_order=cfg.tasks.get("name", "custom"), experiment=cfg.get("experiment_name", "default"),
            protocol=protocol_name(cfg, None),
            eval_scenarios=self.eval_names, eval_episodes=int(c.eval.episodes),
            matrices={k: matrix_rows(m) for k, m in self.mats.items()},
            initial=None if self.R_init is None else {"success": self.R_init.tolist()},
            metrics=cl_metrics(self.mats["success"], self.tasks, self.eval_names, self.R_init),
            gates=self.gates, task_stats=self.task_stats, identity=self.identity, experts=self.experts)

    def log_training(self, step: int, values: dict) -> None:
        """``learn_task``'s ``log_fn``: the training losses at ``step`` of the current task."""
        if self.logger is not None:
            for k, v in values.items():
                self.logger.log_scalar(k, v, step=self.step0 + step)


def prepare(cfg: DictConfig, run_dir: Path) -> ContinualRun:
    """The run folder, its identity check and resume point, the learner and the records so far.

    Args:
        cfg: a config :func:`check_continual_config` accepted.
        run_dir: the Hydra run folder (the output folder when ``continual.out_dir`` is unset).

    Returns:
        The run, at its first unfinished task (``start``), restored from the checkpoint before it.

    Raises:
        ConfigError: when the folder was written by a run with another config.
        CheckpointError: when the checkpoint to resume from is unreadable or does not fit.
    """
    from mope.experts.datasets import expert_record

    from mope.logging import make_logger

    c = cfg.continual
    tasks = list(cfg.tasks.order)
    eval_names = list(c.eval.scenarios or tasks)
    out = output_dir(cfg, run_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpts = Checkpoints(out / CHECKPOINTS_DIR, "task")
    ckpts.folder.mkdir(exist_ok=True)
    identity = continual_identity(cfg)
    check_same_run(out, identity)
    source = trained_source(cfg, out, identity)
    start = ckpts.last_finished(len(tasks)) + 1
    state = ckpts.load(start - 1, identity) if start > 0 else None

    datasets, held_out = make_split_datasets(cfg, tasks, float(cfg.continual.validation.fraction))
    obs_dim, action_dim = datasets[0]["observation"].shape[-1], datasets[0]["action"].shape[-1]
    policy, method, replay = make_policy(cfg, obs_dim, action_dim), make_method(cfg), make_replay(cfg)
    logger = make_logger(cfg, out, exp_name=f"{cfg.method.name}")
    env_cfg = to_container(cfg.env)
    backend = env_cfg.pop("backend")
    run = ContinualRun(cfg=cfg, out=out, checkpoints=ckpts, identity=identity, tasks=tasks, eval_names=eval_names,
                       specs=[scenario_from_config(cfg, n) for n in eval_names], start=start, backend=backend,
                       env_cfg=env_cfg, datasets=datasets, held_out=held_out, obs_dim=obs_dim, action_dim=action_dim, policy=policy,
                       method=method, replay=replay, logger=logger,
                       mats={k: np.full((len(tasks), len(eval_names)), np.nan) for k in OUTCOMES},
                       experts={name: expert_record(cfg, name) for name in tasks}, source=source)
    if state is not None:
        resume(run, state)
    run.step0 = sum(s.get("steps", 0) + s.get("extra_steps", 0) for s in run.task_stats)
    return run


def resume(run: ContinualRun, state: dict) -> None:
    """Restores the learner and the records of the finished tasks from the checkpoint of the last one.

    The checkpoint holds the results record of its task, so a kill between the checkpoint and
    results.json (or a missing results.json) loses nothing: the records are rebuilt from it.

    Args:
        run: the run as :func:`prepare` built it, ``run.start > 0``.
        state: checkpoint ``run.start - 1``.

    Raises:
        CheckpointError: when the checkpoint's policy sizes are not those of the datasets.
    """
    start, path = run.start, run.checkpoints.path(run.start - 1)
    saved = state["policy"]
    if (saved["obs_dim"], saved["action_dim"]) != (run.obs_dim, run.action_dim):
        raise CheckpointError(f"checkpoint {path} is of a policy on obs/action sizes "
                              f"{saved['obs_dim']}/{saved['action_dim']}, the datasets give "
                              f"{run.obs_dim}/{run.action_dim}; delete {run.out} to start over")
    run.policy = restore_policy(run.cfg, saved, path)
    run.method.load_state_dict(state["method"])
    prev = Results.from_json(state["results"], f"checkpoint {path}")
    for k in OUTCOMES:
        run.mats[k][:start] = matrix_array(prev.matrices[k])[:start]
    run.gates, run.task_stats = prev.gates, prev.task_stats[:start]
    run.R_init = None if prev.initial is None else np.asarray(prev.initial["success"], dtype=float)
    for t in range(start):  # a task's DAgger rows are part of its data (and of the reservoir)
        if dagger_path(run.out, t).is_file():
            run.datasets[t] = torch.cat([run.datasets[t], load_rows(dagger_path(run.out, t))])
    restore_data_state(run.method, run.replay, list(enumerate(run.datasets[:start])), state.get("replay"))
    print(f"resuming {run.out} at task {start} ({run.tasks[start] if start < len(run.tasks) else 'done'})")


def evaluate_initial(run: ContinualRun, runner: EpisodeRunner) -> None:
    """``R_init``, the success before any task (``continual.eval.initial``; a fresh run only)."""
    c = run.cfg.continual
    if c.eval.initial and run.R_init is None and c.eval.episodes > 0 and run.start == 0:
        with seeded(run.cfg.seed, "eval", -1), measured("initial_eval") as cost:
            init = evaluate(run.policy, run.method, runner, run.specs, int(c.eval.episodes), progress=c.progress,
                            tasks=run.tasks, offset=int(c.eval.get("offset", 0)))
        run.initial_cost = {**cost, **episode_cost(init, run.eval_names, "initial_eval")}
        run.R_init = np.array([init[n]["success"] for n in run.eval_names])


def train_task(run: ContinualRun, t: int, runner: EpisodeRunner | None = None) -> dict:
    """Learns task ``t`` (:func:`~mope.stream_steps.learn_task`) and records its training statistics.

    With ``continual.dagger.rounds > 0`` (and a ``runner``) the learner's own states, labelled by the
    task's expert, join the task's data (:mod:`mope.dagger`); they are saved for a resume.

    Returns:
        The task's row of ``task_stats``: ``{"task": name, steps, losses…}``, with the task's
        ``train_wall_seconds`` and ``train_cpu_seconds`` (the fit and any DAgger rounds). With
        ``continual.trained_from``, :func:`load_trained_task` instead.
    """
    if run.source is not None:
        return load_trained_task(run, t)
    aggregate = on_aggregated = None
    if runner is not None and int(run.cfg.continual.dagger.rounds) > 0:
        spec = scenario_from_config(run.cfg, run.tasks[t])
        aggregate = make_aggregator(run.cfg, spec, t, runner)
        on_aggregated = lambda rows: save_rows(dagger_path(run.out, t), rows)  # noqa: E731
    with measured("train") as cost:
        run.policy, stats = learn_task(run.cfg, t, run.datasets[t], run.policy, run.method, run.replay,
                                       run.log_training, held_out=list(zip(run.tasks[: t + 1], run.held_out[: t + 1])),
                                       aggregate=aggregate, on_aggregated=on_aggregated)
    stats = {**stats, **cost, **(run.initial_cost if t == 0 else {})}
    run.step0 += stats.get("steps", 0) + stats.get("extra_steps", 0)
    number = lambda v: None if v is None else float(v)  # noqa: E731
    stats = {"task": run.tasks[t], **{k: [number(x) for x in v] if isinstance(v, list) else float(v)
                                      for k, v in stats.items()}}
    run.task_stats.append(stats)
    return stats


def load_trained_task(run: ContinualRun, t: int) -> dict:
    """Task ``t`` without training: the policy and method state of ``continual.trained_from``'s
    checkpoint ``task_<t>.pt``, rebuilt with this run's config (so its test-time keys act).

    Returns:
        The task's ``task_stats`` row: the source run's training entries for task ``t`` (what the
        weights cost to train; not its evaluation's), with ``trained_from`` naming the folder.

    Raises:
        ConfigError: naming ``continual.trained_from`` when that run has not finished task ``t``.
        CheckpointError: when the checkpoint is unreadable or not the source record's.
    """
    src, record = run.source
    path = src / CHECKPOINTS_DIR / f"task_{t}.pt"
    require(path.is_file(), "continual.trained_from",
            f"{src} has no checkpoint of task {t} ({run.tasks[t]}); finish that run first (its command resumes it)")
    state = load_checkpoint(path, record.get("identity"))
    run.policy = restore_policy(run.cfg, state["policy"], path)
    run.method.load_state_dict(state["method"])
    trained = Results.from_json(state["results"], f"checkpoint {path}").task_stats[t]
    stats = {**{k: v for k, v in trained.items() if not k.startswith(("eval_", "initial_eval_"))},
             "trained_from": str(src), **(run.initial_cost if t == 0 else {})}
    run.step0 += stats.get("steps", 0) + stats.get("extra_steps", 0)
    run.task_stats.append(stats)
    return stats


def evaluate_task(run: ContinualRun, runner: EpisodeRunner, t: int) -> None:
    """The evaluation after task ``t``: row ``t`` of every matrix, the gates, the logger,
    ``episodes_task_<t>.json`` and the evaluation's cost in task ``t``'s ``task_stats`` row
    (``eval_wall_seconds``, ``eval_cpu_seconds``, ``eval_episodes``, ``eval_env_steps``; nothing when
    the evaluation has 0 episodes)."""
    c = run.cfg.continual
    episodes = eval_episodes(c, last=t == len(run.tasks) - 1)
    if episodes <= 0:
        return
    with seeded(run.cfg.seed, "eval", t), measured("eval") as cost:
        ev = evaluate(run.policy, run.method, runner, run.specs, episodes, progress=c.progress, tasks=run.tasks,
                      offset=int(c.eval.get("offset", 0)))
    if run.task_stats and run.task_stats[-1].get("task") == run.tasks[t]:
        run.task_stats[-1].update(cost, **episode_cost(ev, run.eval_names, "eval"))
    for j, name in enumerate(run.eval_names):
        for k in OUTCOMES:
            run.mats[k][t, j] = ev[name][k]
        if "gate_weights" in ev[name]:
            run.gates.setdefault(name, []).append(
                {"after_task": t, "weights": ev[name]["gate_weights"], "entropy": ev[name]["gate_entropy"],
                 "argmax_share": ev[name]["gate_argmax_share"]})
    _log_eval(run.logger, t, ev, run.eval_names, run.mats["success"], run.tasks)
    atomic_write_text(run.out / f"episodes_task_{t}.json", json.dumps({n: ev[n]["episodes_detail"] for n in run.eval_names}))


def write_task(run: ContinualRun, t: int, stats: dict) -> None:
    """Checkpoint ``task_<t>.pt``, then ``results.json`` and ``success_matrix.csv``.

    Checkpoint first, then results: a results.json row always has its checkpoint, and the checkpoint
    holds the same record, so resuming after a kill between the two rebuilds it.
    """
    record = run.results(complete=t == len(run.tasks) - 1).to_json()
    run.checkpoints.save(t, task=t, identity=json.dumps(run.identity),
                         policy=policy_state(run.policy, range(t + 1), run.obs_dim, run.action_dim),
                         method=run.method.state_dict(), replay=replay_state(run.replay), results=record)
    atomic_write_text(run.out / RESULTS_FILE, record)
    atomic_write_text(run.out / "success_matrix.csv", matrix_csv(run.eval_names, run.tasks, run.mats["success"]))
    print(f"task {t} ({run.tasks[t]}) trained: {stats['steps']:.0f} steps, loss_bc {stats.get('loss_bc', float('nan')):.4f}; "
          + ", ".join(f"{n} {run.mats['success'][t, j]:.2f}" for j, n in enumerate(run.eval_names)))


def finish(run: ContinualRun) -> dict:
    """Writes the complete record and the matrix, prints them and flushes the logger.

    Returns:
        The record (:meth:`Results.to_dict`), as ``results.json`` holds it.
    """
    cfg, c = run.cfg, run.cfg.continual
    final = run.results(complete=True)
    atomic_write_text(run.out / RESULTS_FILE, final.to_json())
    atomic_write_text(run.out / "success_matrix.csv", matrix_csv(run.eval_names, run.tasks, run.mats["success"]))
    print(f"\n{cfg.method.name} on {run.backend}, seed {cfg.seed}: success matrix R[t, j] ({c.eval.episodes} held-out "
          f"episodes each, {eval_episodes(c, last=True)} after the last task)")
    print(format_matrix(run.eval_names, run.tasks, run.mats["success"]))
    print("  ".join(f"{k} {v:.3f}" for k, v in final.metrics.items() if v is not None))
    print(f"results: {run.out / RESULTS_FILE}")
    logger = run.logger
    if logger is not None and hasattr(logger, "experiment") and hasattr(logger.experiment, "flush"):
        logger.experiment.flush()
    return final.to_dict()


def run_continual(cfg: DictConfig, run_dir: Path) -> dict:
    """Runs the task stream for ``cfg.method`` (resuming at the first unfinished task).

    Args:
        cfg: the composed config.
        run_dir: the Hydra run folder.

    Returns:
        The results record written to ``results.json`` (:class:`mope.results.Results` as a dict).
    """
    check_continual_config(cfg)
    run = prepare(cfg, run_dir)
    with EpisodeRunner(run.backend, run.env_cfg, int(cfg.continual.eval.num_workers)) as runner:
        evaluate_initial(run, runner)
        for t in range(run.start, len(run.tasks)):
            stats = train_task(run, t, runner)
            evaluate_task(run, runner, t)
            write_task(run, t, stats)
    return finish(run)


def _log_eval(logger, t: int, ev: dict, names: Sequence[str], R: np.ndarray, tasks: Sequence[str]) -> None:
    if logger is None:
        return
    for name in names:
        for k in ("success", "crash", "out_of_road", "return_"):
            logger.log_scalar(f"eval/{name}/{k.rstrip('_')}", ev[name][k], step=t)
        for k, w in enumerate(ev[name].get("gate_weights", [])):
            logger.log_scalar(f"moe/{name}/gate_weight_{k}", w, step=t)
        if "gate_entropy" in ev[name]:
            logger.log_scalar(f"moe/{name}/gate_entropy", ev[name]["gate_entropy"], step=t)
    if "gate_entropy" in ev[names[0]]:
        logger.log_scalar("moe/gate_entropy", float(np.mean([ev[n]["gate_entropy"] for n in names])), step=t)
        K = len(ev[names[0]]["gate_weights"])
        for k in range(K):
            logger.log_scalar(f"moe/gate_weight_{k}", float(np.mean([ev[n]["gate_weights"][k] for n in names])), step=t)
    for k, v in cl_metrics(R, tasks, names, None).items():
        if v is not None:
            logger.log_scalar(k, v, step=t)
