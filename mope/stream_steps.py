"""The steps every stream loop takes on its learner: the task datasets, learning one task, and
closed-loop evaluation.

Both the scenario-adaptation loop (:mod:`mope.continual`) and case generalization
(:mod:`mope.case_generalization`) learn a task with :func:`learn_task` (Algorithm 1's inner step:
W̃ from the task data and the reservoir, the method's hooks, ``fit_task``) and evaluate the policy
with :func:`evaluate` through a :class:`PolicyActor` (no task label is given at test time).
"""

from __future__ import annotations

import time
from typing import Any, Callable, Sequence

import numpy as np
import torch
from omegaconf import DictConfig
from tensordict import TensorDict
from torch import nn

from mope.config import ConfigError
from mope.envs.scenarios import ScenarioSpec
from mope.eval import EpisodeResult, EpisodeRunner, episode_details, eval_jobs, summarize
from mope.seeding import seeded


TRAIN_KEYS = ("observation", "action", "action_loc", "action_scale")


def make_datasets(cfg: DictConfig, tasks: Sequence[str]) -> list[TensorDict]:
    """Each task's expert dataset (collected on first use, reused after), all of one size.

    Args:
        cfg: the composed config (``dataset``, ``scenarios``, ``env``).
        tasks: the task (scenario) names, in stream order.

    Returns:
        Per task: ``observation``, ``action``, ``action_loc`` and ``action_scale``.

    Raises:
        ConfigError: naming ``tasks.order`` when two datasets have different observation sizes.
    """
    return make_split_datasets(cfg, tasks, 0.0)[0]


def make_split_datasets(cfg: DictConfig, tasks: Sequence[str], fraction: float) -> tuple[list[TensorDict], list[TensorDict]]:
    """:func:`make_datasets`, with the last ``fraction`` of each dataset's episodes held out.

    Whole episodes are held out (states of one episode are close to each other, so a random split
    of transitions would read as generalisation what is memorisation). ``fraction`` 0 holds out
    nothing and returns the datasets whole.

    Returns:
        ``(train, held_out)``: per task, the training part and the held-out part (empty at 0).
    """
    from mope.experts.datasets import check_expert_for, dataset_for, load_dataset

    for name in tasks:  # every task's expert before the first collection: a wrong one fails at once
        check_expert_for(cfg, name)
    train, held_out = [], []
    for name in tasks:
        data = load_dataset(dataset_for(cfg, name))
        if train and data["observation"].shape[-1] != train[0]["observation"].shape[-1]:
            raise ConfigError(
                f"config key `tasks.order`: the datasets of {tasks[0]!r} and {name!r} have different "
                "observation sizes; collect them on the same env")
        fit, rest = split_episodes(data, fraction)
        train.append(fit.select(*TRAIN_KEYS))
        held_out.append(rest.select(*TRAIN_KEYS))
    return train, held_out


def split_episodes(data: TensorDict, fraction: float) -> tuple[TensorDict, TensorDict]:
    """``data`` split into its first episodes and its last ``fraction`` of episodes (by the
    ``episode`` key; rows in order where there is none). Slices, so a memory-mapped dataset stays on disk."""
    n = len(data)
    if fraction <= 0:
        return data, data[:0]
    if "episode" in data.keys():
        episode = data["episode"]
        ids = torch.unique(episode)
        first_held = ids[min(len(ids) - 1, int(round(len(ids) * (1 - fraction))))]
        if bool((episode[1:] >= episode[:-1]).all()):  # episodes are contiguous and in order: a slice
            cut = int(torch.searchsorted(episode.contiguous(), first_held))
        else:
            keep = episode < first_held
            return data[keep], data[~keep]
    else:
        cut = n - max(1, int(round(n * fraction)))
    if cut <= 0 or cut >= n:
        raise ConfigError(f"config key `continual.validation.fraction`: {fraction} leaves "
                          f"{'no training' if cut <= 0 else 'no held-out'} data in a dataset of {n} transitions")
    return data[:cut], data[cut:]


def held_out_losses(policy: nn.Module, method: Any, held: Sequence[tuple[str, TensorDict]], tasks: str = "current",
                    max_rows: int = 8192) -> Callable[[], dict[str, float]]:
    """A ``validate`` for :func:`~mope.cl_baselines.fit_task`: the method's imitation error of the
    policy's action on each held-out set (its first ``max_rows`` rows), in eval mode, no gradients."""
    from mope.cl_baselines.train import forward

    sets = [(name, data[:max_rows].to_tensordict()) for name, data in held]

    @torch.no_grad()
    def validate() -> dict[str, float]:
        was_training = policy.training
        policy.eval()
        out = {}
        for name, data in sets:
            output = forward(policy, data)
            out[f"val/loss_bc/{name}"] = float(method.imitation_error(output.get("action"), data).mean())
        policy.train(was_training)
        values = list(out.values())
        out["val/loss_bc"] = values[-1] if tasks == "current" else sum(values) / len(values)
        return out

    return validate


class PolicyActor:
    """Evaluation's view of a (policy, method) pair: actions, per-episode gate statistics.

    The method's ``act`` decides how the policy acts at test time (OWL's bandit picks a head per
    episode slot); no task label is passed.

    Args:
        policy: the policy network.
        method: the continual method (its ``act``, ``begin_episode`` and ``observe_episode``).
    """

    def __init__(self, policy: nn.Module, method: Any):
        self.policy, self.method = policy, method
        self._gate: dict[int, list[np.ndarray]] = {}

    def act(self, obs: np.ndarray, slots: Sequence[int]) -> np.ndarray:
        """The actions for a batch of observations, one per episode slot (gate weights recorded)."""
        td = TensorDict({"observation": torch.as_tensor(obs)}, batch_size=[len(obs)])
        with torch.no_grad():
            out = self.method.act(self.policy, td, list(slots))
        gates = out.get("gate_weights", None)
        if gates is not None:
            for k, slot in enumerate(slots):
                self._gate.setdefault(slot, []).append(gates[k].numpy().astype(np.float64))
        return out.get("action").numpy()

    def begin_episode(self, slot: int) -> None:
        """Starts recording the gate of ``slot``'s new episode."""
        self._gate[slot] = []
        self.method.begin_episode(slot)

    def end_episode(self, slot: int, result: EpisodeResult) -> None:
        """Feeds the return to the method and stores the episode's gate statistics and the method's
        :meth:`~mope.cl_baselines.base.Method.episode_info` in ``result.extra``."""
        info = self.method.episode_info(slot)
        if info:
            result.extra["episode_info"] = info
        self.method.observe_episode(result.return_, slot)
        g = self._gate.pop(slot, [])
        if g:
            g = np.stack(g)
            result.extra["gate_weights"] = g.mean(0).tolist()
            result.extra["gate_entropy"] = float(-(g * np.log(np.clip(g, 1e-12, None))).sum(1).mean())
            # Steps on which each expert had the largest weight (routing accuracy reads these).
            result.extra["gate_argmax"] = np.bincount(g.argmax(1), minlength=g.shape[1]).tolist()


def evaluate(policy: nn.Module, method: Any, runner: EpisodeRunner, specs: Sequence[ScenarioSpec], episodes: int,
             progress: bool = True, tasks: Sequence[str] | None = None, offset: int = 0) -> dict[str, dict[str, Any]]:
    """Closed-loop evaluation on every scenario; one evaluation stream per scenario (no task label).

    Args:
        policy, method: the learner; the policy is in eval mode during the episodes, training mode after.
        runner: plays the episodes.
        specs: the scenarios.
        episodes: held-out episodes per scenario, from the ``offset``-th eval seed on.
        progress: show a progress bar.
        tasks: the stream's task names; a method that uses a task hint (oracle references) gets the
            index of the scenario among them.
        offset: the first held-out seed index.

    Returns:
        Per scenario: the rates of :func:`mope.eval.summarize`, the mean gate weights and entropy
        (mixtures), and the per-episode outcomes.
    """
    policy.eval()
    out = {}
    for spec in specs:
        method.begin_eval(policy, task_hint=(list(tasks).index(spec.name) if tasks and spec.name in tasks else None))
        actor = PolicyActor(policy, method)
        results = runner.run(actor, eval_jobs([spec], episodes, offset), progress=progress, desc=f"eval {spec.name}")
        row = summarize(results)[spec.name]
        gates = [r.extra["gate_weights"] for r in results if "gate_weights" in r.extra]
        if gates:
            row["gate_weights"] = np.mean(gates, 0).tolist()
            row["gate_entropy"] = float(np.mean([r.extra["gate_entropy"] for r in results]))
            counts = np.sum([r.extra["gate_argmax"] for r in results if "gate_argmax" in r.extra], 0)
            row["gate_argmax_share"] = (counts / max(1, counts.sum())).tolist()  # over every step of every episode
        row["episodes_detail"] = episode_details(results)
        out[spec.name] = row
    policy.train()
    return out


def learn_task(cfg: DictConfig, t: int, data: TensorDict, policy: nn.Module, method: Any, replay: Any,
               log_fn: Callable[[int, dict], None] | None = None,
               held_out: Sequence[tuple[str, TensorDict]] = (),
               aggregate: Callable[[nn.Module, Any, int], tuple[TensorDict, dict]] | None = None,
               on_aggregated: Callable[[TensorDict], None] | None = None) -> tuple[nn.Module, dict]:
    """One task of Algorithm 1: W̃_t from ``data`` and the reservoir, the method's hooks, training.

    Each task draws from its own seed (``seed * 1000 + t``), so a resumed run trains exactly as an
    unbroken one.

    Args:
        cfg: the composed config (``seed`` and the ``continual`` training budget).
        t: the task index (its replay buffer and the method's hooks are keyed by it).
        data: the task's dataset W_t (``observation``, ``action``, ``action_loc``, ``action_scale``).
        policy, method, replay: the run's state; ``method.before_task`` may return a grown policy.
        log_fn: ``fn(step, values)`` for the training losses (``None``: no logging).
        held_out: ``(name, data)`` of held-out episodes, this task's last: their imitation losses are
            logged as ``val/loss_bc/<name>`` (``continual.validation``); ``val/loss_bc`` is this
            task's (``validation.tasks=current``) or the mean over all of them (``seen``).
        aggregate: ``continual.dagger``'s round (:func:`mope.dagger.make_aggregator`): after the task's
            training, ``dagger.rounds`` times, the learner's states labelled by the expert join ``data``
            and the learner trains ``dagger.steps`` more steps; ``None``: no aggregation.
        on_aggregated: called with all aggregated rows once the rounds are done (the loop saves them).

    Returns:
        ``(policy, stats)``: the trained policy and :func:`~mope.cl_baselines.fit_task`'s statistics.
    """
    from mope.cl_baselines import fit_task
    from mope.errors import TrainingError

    c = cfg.continual
    with seeded(cfg.seed, "train", t):
        current = replay.task_buffer(t, data)
        policy = method.before_task(t, policy)
        source = method.train_data(t, current, replay.history if len(replay.history) else None)
        v = c.validation
        held = [(n, d) for n, d in held_out if len(d)]
        validate = held_out_losses(policy, method, held, str(v.tasks)) if held and float(v.fraction) > 0 else None

        def fit(source, steps: int, offset: int) -> dict:
            # offset: steps already taken in this task, so the logger's x axis goes on across DAgger rounds
            log = None if log_fn is None else (lambda step, values: log_fn(offset + step, values))
            try:
                return fit_task(policy, method, source, steps=steps, batch_size=int(c.batch_size),
                                lr=float(c.lr), weight_decay=float(c.weight_decay),
                                grad_clip=None if c.grad_clip is None else float(c.grad_clip),
                                log_every=int(c.log_every), log_fn=log, lr_schedule=str(c.lr_schedule),
                                lr_final_ratio=float(c.lr_final_ratio), validate=validate,
                                validate_every=int(v.every), keep_best=bool(v.keep_best),
                                ema_decay=None if c.get("ema_decay") is None else float(c.ema_decay))
            except TrainingError as err:
                raise TrainingError(f"task {t}: {err}") from err

        stats = fit(source, method.task_steps(t, int(c.steps_per_task)), 0)
        if aggregate is not None:
            rounds, added = [], []
            for k in range(int(c.dagger.rounds)):
                rows, info = aggregate(policy, method, k)
                if len(rows):
                    added.append(rows.select(*TRAIN_KEYS))
                    data = torch.cat([data.select(*TRAIN_KEYS), added[-1]])
                    current = replay.task_buffer(t, data)
                    source = method.train_data(t, current, replay.history if len(replay.history) else None)
                    more = fit(source, int(c.dagger.steps), int(stats["steps"] + stats["extra_steps"]))
                    totals = {key: stats[key] + more[key] for key in ("steps", "extra_steps", "seconds")}
                    stats.update(more)
                    stats.update(totals)
                rounds.append(info)
            stats["dagger_rows"] = sum(len(a) for a in added)
            stats["dagger_learner_success"] = [r["learner_success"] for r in rounds]
            if on_aggregated is not None and added:
                on_aggregated(torch.cat(added))
        method.after_task(t, policy, current)
        replay.add_to_history(t)
    return policy, stats


# ------------------------------------------------------------------------------------------ cost
class measured:
    """Wall and CPU time of a block: ``with measured("eval") as cost: ...`` fills ``cost`` with
    ``eval_wall_seconds`` and ``eval_cpu_seconds``.

    The CPU time is this process's (``time.process_time``: every thread, no child process). The
    stream runs single-threaded (``num_threads: 1``) with in-process evaluation by default, so it
    is the core-seconds a job costs, which a shared machine's load does not change; the wall time
    does change with it.
    """

    def __init__(self, prefix: str):
        self.prefix, self.cost = prefix, {}

    def __enter__(self) -> dict[str, float]:
        self._wall, self._cpu = time.perf_counter(), time.process_time()
        return self.cost

    def __exit__(self, *exc) -> None:
        self.cost[f"{self.prefix}_wall_seconds"] = time.perf_counter() - self._wall
        self.cost[f"{self.prefix}_cpu_seconds"] = time.process_time() - self._cpu


def episode_cost(ev: dict, names: Sequence[str], prefix: str) -> dict[str, float]:
    """The number of episodes and env steps an evaluation played (``<prefix>_episodes``, ``…_env_steps``)."""
    episodes = [e for n in names for e in ev[n].get("episodes_detail", [])]
    return {f"{prefix}_episodes": float(len(episodes)),
            f"{prefix}_env_steps": float(sum(int(e.get("length", 0)) for e in episodes))}
