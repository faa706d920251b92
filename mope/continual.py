"""``stage=continual``: the continual-learning loop of Algorithm 1, for every method.

For each task of the stream (``tasks.order``): build W̃_i (the task's expert dataset and the
reservoir of earlier tasks' data), let the method grow / prepare the policy, train it, then
evaluate it closed-loop on every evaluation scenario over held-out seeds. The success matrix
``R[t, j]`` (success on scenario j after task t) and the crash / out-of-road matrices are written
after every task; the policy and the method's state are checkpointed per task, so running the same
command again resumes at the first unfinished task. A checkpoint (``checkpoints/task_<t>.pt``) holds
only tensors and plain data (loaded with ``weights_only=True``: a planted file cannot run code) and
the results record of its task, from which a resume rebuilds ``results.json``.

The recipe, in order: ``make_datasets → make_policy → make_method → make_replay → make_runner``,
then the explicit task loop in :func:`run_continual`.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig
from tensordict import TensorDict

from mope import metrics, safe_io
from mope.config import ConfigError, check_choice, require, to_container
from mope.envs.scenarios import ScenarioSpec, scenario_from_config
from mope.errors import CheckpointError
from mope.eval import EpisodeResult, EpisodeRunner, eval_jobs, summarize
from mope.io import atomic_write_text
from mope.seeding import seeded

RESULTS = "results.json"
#: The format of ``checkpoints/task_<t>.pt`` (tensors and plain data only, loaded with ``weights_only=True``).
CHECKPOINT_FORMAT = "mope-continual-checkpoint-v2"
#: Outcome matrices kept per run (rows: after task t; columns: evaluation scenario j).
MATRICES = ("success", "crash", "out_of_road", "timeout", "route_completion", "return_")


# --------------------------------------------------------------------------- the recipe's parts
def make_datasets(cfg: DictConfig, tasks: Sequence[str]) -> list[TensorDict]:
    """Each task's expert dataset (collected on first use, reused after), all of one size."""
    from mope.experts.datasets import check_expert_for, dataset_for, load_dataset

    for name in tasks:  # every task's expert before the first collection: a wrong one fails at once
        check_expert_for(cfg, name)
    datasets = []
    for name in tasks:
        data = load_dataset(dataset_for(cfg, name))
        if datasets and data["observation"].shape[-1] != datasets[0]["observation"].shape[-1]:
            raise ConfigError(
                f"config key `tasks.order`: the datasets of {tasks[0]!r} and {name!r} have different "
                "observation sizes; collect them on the same env")
        datasets.append(data.select("observation", "action", "action_loc", "action_scale"))
    return datasets


def make_policy(cfg: DictConfig, obs_dim: int, action_dim: int):
    """The policy network of ``cfg.policy`` with sizes from the data, its initial weights drawn from
    the ``policy_init`` seed (:mod:`mope.seeding`): the same whatever ran before it."""
    with seeded(cfg.seed, "policy_init"):
        return instantiate(cfg.policy)(obs_dim=obs_dim, action_dim=action_dim)


def make_method(cfg: DictConfig):
    """The continual method of ``cfg.method`` (told which network ``cfg.policy`` builds)."""
    return instantiate(cfg.method, policy=cfg.policy.name)


def make_replay(cfg: DictConfig):
    """Per-task buffers and the reservoir history (``cfg.replay``)."""
    return instantiate(cfg.replay)


class PolicyActor:
    """Evaluation's view of a (policy, method) pair: actions, per-episode gate statistics.

    The method's ``act`` decides how the policy acts at test time (OWL's bandit picks a head per
    episode slot); no task label is passed.
    """

    def __init__(self, policy, method):
        self.policy, self.method = policy, method
        self._gate: dict[int, list[np.ndarray]] = {}

    def act(self, obs: np.ndarray, slots: Sequence[int]) -> np.ndarray:
        td = TensorDict({"observation": torch.as_tensor(obs)}, batch_size=[len(obs)])
        with torch.no_grad():
            out = self.method.act(self.policy, td, list(slots))
        gates = out.get("gate_weights", None)
        if gates is not None:
            for k, slot in enumerate(slots):
                self._gate.setdefault(slot, []).append(gates[k].numpy().astype(np.float64))
        return out.get("action").numpy()

    def begin_episode(self, slot: int) -> None:
        self._gate[slot] = []
        self.method.begin_episode(slot)

    def end_episode(self, slot: int, result: EpisodeResult) -> None:
        self.method.observe_episode(result.return_, slot)
        g = self._gate.pop(slot, [])
        if g:
            g = np.stack(g)
            result.extra["gate_weights"] = g.mean(0).tolist()
            result.extra["gate_entropy"] = float(-(g * np.log(np.clip(g, 1e-12, None))).sum(1).mean())
            # Steps on which each expert had the largest weight (routing accuracy reads these).
            result.extra["gate_argmax"] = np.bincount(g.argmax(1), minlength=g.shape[1]).tolist()


def evaluate(policy, method, runner: EpisodeRunner, specs: Sequence[ScenarioSpec], episodes: int,
             progress: bool = True, tasks: Sequence[str] | None = None, offset: int = 0) -> dict[str, dict[str, Any]]:
    """Closed-loop evaluation on every scenario; one evaluation stream per scenario (no task label).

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
        row["episodes_detail"] = [
            dict(seed=r.scenario_seed, success=r.success, crash=r.crash, out_of_road=r.out_of_road,
                 timeout=r.timeout, return_=round(r.return_, 3), length=r.length) for r in results]
        out[spec.name] = row
    policy.train()
    return out


def learn_task(cfg: DictConfig, t: int, data: TensorDict, policy, method, replay, log_fn=None):
    """One task of Algorithm 1: W̃_t from ``data`` and the reservoir, the method's hooks, training.

    Each task draws from its own seed (``seed * 1000 + t``), so a resumed run trains exactly as an
    unbroken one.

    Args:
        cfg: the composed config (``seed`` and the ``continual`` training budget).
        t: the task index (its replay buffer and the method's hooks are keyed by it).
        data: the task's dataset W_t (``observation``, ``action``, ``action_loc``, ``action_scale``).
        policy, method, replay: the run's state; ``method.before_task`` may return a grown policy.
        log_fn: ``fn(step, values)`` for the training losses (``None``: no logging).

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
        try:
            stats = fit_task(policy, method, source, steps=int(c.steps_per_task), batch_size=int(c.batch_size),
                             lr=float(c.lr), weight_decay=float(c.weight_decay),
                             grad_clip=None if c.grad_clip is None else float(c.grad_clip),
                             log_every=int(c.log_every), log_fn=log_fn)
        except TrainingError as err:
            raise TrainingError(f"task {t}: {err}") from err
        method.after_task(t, policy, current)
        replay.add_to_history(t)
    return policy, stats


def replay_state(replay) -> dict:
    """What a checkpoint keeps of the replay, as tensors: the reservoir's items, its write count and
    generator, and each task buffer's generator.

    Training draws from the reservoir and the task buffers with their own generators, which moves
    them; rebuilding from the datasets alone would give another reservoir and other batches.
    """
    h = replay.history
    n = len(h)
    return {"history": {"data": h.storage.get(torch.arange(n)).to("cpu") if n else None,
                        "write_count": int(h._writer._write_count),
                        "rng": None if h._rng is None else h._rng.get_state()},
            "task_rng": {t: b._rng.get_state() for t, b in replay.tasks.items() if b._rng is not None}}


def _restore_history(history, saved: dict) -> None:
    """Puts :func:`replay_state`'s reservoir back into a fresh (empty) history buffer."""
    data = saved["data"]
    if data is not None and len(data):
        history.storage.set(torch.arange(len(data)), data.to(history.storage.device))
    history._writer._write_count = int(saved["write_count"])
    if saved.get("rng") is not None and history._rng is not None:
        history._rng.set_state(saved["rng"])


def restore_data_state(method, replay, finished: Sequence[tuple[int, TensorDict]], saved: dict | None = None) -> None:
    """Rebuilds the data state of finished tasks on resume: their task buffers, the method's data
    sources (Joint's union) and the reservoir, as the unbroken run left them.

    Args:
        method, replay: a freshly built method (its checkpointed state loaded) and replay.
        finished: ``(task index, dataset)`` of every finished task, in stream order.
        saved: :func:`replay_state` from the checkpoint (``None``: refill the reservoir from the
            datasets, which matches the unbroken run only if nothing sampled from it).
    """
    for t, data in finished:
        current = replay.task_buffer(t, data)
        method.train_data(t, current, replay.history if len(replay.history) else None)
        if saved is None:
            replay.add_to_history(t)
    if saved is not None:
        _restore_history(replay.history, saved["history"])
        for t, rng_state in saved["task_rng"].items():
            replay.tasks[t]._rng.set_state(rng_state)


# ------------------------------------------------------------------------------- checkpoints
def policy_state(policy, grown: Sequence[int], obs_dim: int, action_dim: int) -> dict:
    """The policy as data: weights, which parameters train, the modules' scalar attributes (OWL's
    active head…) and ``grown``, the task ids ``method.before_task`` was called with (in order), from
    which :func:`restore_policy` rebuilds the grown structure (MoPE / PEN columns, OWL heads)."""
    attrs = {name: {k: v for k, v in vars(m).items() if not k.startswith("_") and isinstance(v, (bool, int, float, str))}
             for name, m in policy.named_modules()}
    return {"weights": {k: v.detach().cpu().clone() for k, v in policy.state_dict().items()},
            "requires_grad": {k: bool(p.requires_grad) for k, p in policy.named_parameters()},
            "attributes": attrs, "grown": [int(t) for t in grown], "obs_dim": int(obs_dim), "action_dim": int(action_dim)}


def restore_policy(cfg: DictConfig, saved: dict, path: Path):
    """Rebuilds the policy of :func:`policy_state`: a fresh ``cfg.policy``, grown by replaying a fresh
    method's ``before_task`` over ``saved["grown"]``, then its weights, trainable flags and attributes.

    Raises:
        CheckpointError: naming ``path`` when the saved weights do not fit the rebuilt structure.
    """
    with torch.random.fork_rng(devices=[]):  # growing draws initial weights, which the saved ones replace
        policy = make_policy(cfg, saved["obs_dim"], saved["action_dim"])
        shaper = make_method(cfg)
        for t in saved["grown"]:
            policy = shaper.before_task(int(t), policy)
    try:
        policy.load_state_dict(saved["weights"])
    except (RuntimeError, KeyError) as exc:
        raise CheckpointError(f"checkpoint {path} does not fit the policy this config builds "
                              f"({str(exc).splitlines()[0]}); delete {path.parent} to start over") from exc
    params = dict(policy.named_parameters())
    for k, flag in saved["requires_grad"].items():
        if k in params:
            params[k].requires_grad_(flag)
    modules = dict(policy.named_modules())
    for name, attrs in saved["attributes"].items():
        m = modules.get(name)
        for k, v in attrs.items():
            if m is not None and k in vars(m) and type(vars(m)[k]) is type(v):
                setattr(m, k, v)
    return policy


def load_checkpoint(path: Path, identity: dict | None = None) -> dict:
    """A checkpoint of this module's format (``weights_only``), checked to be of the run ``identity``.

    Raises:
        CheckpointError: naming the file when it is unreadable, holds code, or is of another format.
        ConfigError: when it was written by a run with another config.
    """
    fix = (f"delete it (and any later task_*.pt / iter_*.pt) to resume from the one before, or delete "
           f"{path.parent.parent} to start over (a checkpoint from a mope before tensor-only checkpoints "
           "cannot be resumed)")
    state = safe_io.load(path, "checkpoint", fix)
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        got = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(f"checkpoint {path} has format {got!r}, not {CHECKPOINT_FORMAT!r}; {fix}")
    if identity is not None:
        _check_identity(path, json.loads(state["identity"]), identity)
    return state


def save_checkpoint(path: Path, **state: Any) -> None:
    """Writes a checkpoint (tensors and plain data, atomically; see :func:`load_checkpoint`)."""
    safe_io.save(path, {"format": CHECKPOINT_FORMAT, **state}, what=path.name)


def to_json(obj: Any, **kw: Any) -> str:
    """``json.dumps`` with NaN / inf written as ``null``, so the file is always valid JSON."""
    def clean(x):
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x

    return json.dumps(clean(obj), allow_nan=False, **kw)


# ------------------------------------------------------------------------------ results on disk
def _matrix_csv(names: Sequence[str], tasks: Sequence[str], R: np.ndarray) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["after_task", *names])
    for t, row in enumerate(R):
        w.writerow([tasks[t], *("" if math.isnan(x) else f"{x:.4f}" for x in row)])
    return buf.getvalue()


def format_matrix(names: Sequence[str], tasks: Sequence[str], R: np.ndarray, title: str = "success") -> str:
    """The matrix as an aligned text table (rows: after task t; columns: scenario j)."""
    width = max(12, *(len(n) + 2 for n in names))
    lines = [f"{title + ' after task':<22}" + "".join(f"{n:>{width}}" for n in names)]
    for t, row in enumerate(R):
        cells = "".join(f"{'-':>{width}}" if math.isnan(x) else f"{x:>{width}.3f}" for x in row)
        lines.append(f"{f'{t}: {tasks[t]}':<22}" + cells)
    return "\n".join(lines)


def cl_metrics(R: np.ndarray, tasks: Sequence[str], names: Sequence[str], R_init: np.ndarray | None) -> dict:
    """Average final success, forgetting, BWT and (GEM) FWT over the task scenarios."""
    done = int(np.sum(~np.isnan(R).all(1)))
    if done == 0 or any(t not in names for t in tasks):
        return {}
    cols = [list(names).index(t) for t in tasks]
    Rt = R[:done][:, cols]
    out = {"cl/final_success": metrics.final_success(Rt) if done == len(tasks) else float("nan"),
           "cl/avg_success": float(np.nanmean(R[done - 1])),
           "cl/forgetting": metrics.forgetting(Rt), "cl/bwt": metrics.backward_transfer(Rt)}
    if R_init is not None and done > 1:
        out["cl/fwt"] = metrics.forward_transfer_gem(Rt, R_init[cols][:done])
    return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in out.items()}


# -------------------------------------------------------------------------------------- the loop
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


def output_dir(cfg: DictConfig, run_dir: Path) -> Path:
    """The run's result folder: ``continual.out_dir`` (deterministic, so reruns resume) or the run dir."""
    return Path(cfg.continual.out_dir) if cfg.continual.get("out_dir") else Path(run_dir)


def run_continual(cfg: DictConfig, run_dir: Path) -> dict:
    """Runs the task stream for ``cfg.method``; returns the results dict written to ``results.json``."""
    from mope.logging import make_logger

    check_continual_config(cfg)
    c = cfg.continual
    tasks = list(cfg.tasks.order)
    eval_names = list(c.eval.scenarios or tasks)
    specs = [scenario_from_config(cfg, n) for n in eval_names]
    out = output_dir(cfg, run_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_dir = out / "checkpoints"
    ckpt_dir.mkdir(exist_ok=True)
    identity = {"tasks": tasks, "eval": eval_names, "method": to_container(cfg.method),
                "policy": to_container(cfg.policy), "replay": to_container(cfg.replay),
                "continual": {k: v for k, v in to_container(c).items() if k not in ("out_dir", "progress")},
                "env": to_container(cfg.env), "seed": int(cfg.seed)}
    _check_same_run(out, identity)
    T = len(tasks)
    start = _last_finished(ckpt_dir, T) + 1
    state = load_checkpoint(ckpt_dir / f"task_{start - 1}.pt", identity) if start > 0 else None

    datasets = make_datasets(cfg, tasks)
    obs_dim, action_dim = datasets[0]["observation"].shape[-1], datasets[0]["action"].shape[-1]
    policy = make_policy(cfg, obs_dim, action_dim)
    method = make_method(cfg)
    replay = make_replay(cfg)
    logger = make_logger(cfg, out, exp_name=f"{cfg.method.name}")
    env_cfg = to_container(cfg.env)
    backend = env_cfg.pop("backend")

    J = len(eval_names)
    mats = {k: np.full((T, J), np.nan) for k in MATRICES}
    gates: dict[str, list] = {}
    R_init = None
    task_stats: list[dict] = []

    if state is not None:
        # The checkpoint holds the results record of its task, so a kill between the checkpoint
        # and results.json (or a missing results.json) loses nothing: results are rebuilt from it.
        path = ckpt_dir / f"task_{start - 1}.pt"
        if (state["policy"]["obs_dim"], state["policy"]["action_dim"]) != (obs_dim, action_dim):
            raise CheckpointError(f"checkpoint {path} is of a policy on obs/action sizes "
                                  f"{state['policy']['obs_dim']}/{state['policy']['action_dim']}, the datasets give "
                                  f"{obs_dim}/{action_dim}; delete {out} to start over")
        policy = restore_policy(cfg, state["policy"], path)
        method.load_state_dict(state["method"])
        prev = json.loads(state["results"])
        for k in MATRICES:
            mats[k][:start] = np.asarray([[np.nan if x is None else x for x in row] for row in prev["matrices"][k]],
                                         dtype=float)[:start]
        gates, task_stats = prev.get("gates", {}), prev.get("task_stats", [])[:start]
        R_init = None if prev.get("initial") is None else np.asarray(prev["initial"]["success"], dtype=float)
        restore_data_state(method, replay, list(enumerate(datasets[:start])), state.get("replay"))
        print(f"resuming {out} at task {start} ({tasks[start] if start < T else 'done'})")

    def results(complete: bool) -> dict:
        return {
            "format": "mope-continual-v1", "complete": complete, "method": cfg.method.name,
            "label": str(cfg.get("label") or cfg.method.name), "final_eval_episodes": eval_episodes(c, last=True),
            "eval_offset": int(c.eval.get("offset", 0)),
            "policy": cfg.policy.name, "seed": int(cfg.seed), "backend": backend, "tasks": tasks,
            "task_order": cfg.tasks.get("name", "custom"), "experiment": cfg.get("experiment_name", "default"),
            "eval_scenarios": eval_names, "eval_episodes": int(c.eval.episodes),
            "matrices": {k: [[None if math.isnan(x) else x for x in row] for row in m.tolist()] for k, m in mats.items()},
            "initial": None if R_init is None else {"success": R_init.tolist()},
            "metrics": cl_metrics(mats["success"], tasks, eval_names, R_init),
            "gates": gates, "task_stats": task_stats, "identity": identity,
        }

    step0 = sum(s.get("steps", 0) + s.get("extra_steps", 0) for s in task_stats)
    with EpisodeRunner(backend, env_cfg, int(c.eval.num_workers)) as runner:
        if c.eval.initial and R_init is None and c.eval.episodes > 0 and start == 0:
            with seeded(cfg.seed, "eval", -1):
                init = evaluate(policy, method, runner, specs, int(c.eval.episodes), progress=c.progress, tasks=tasks,
                                offset=int(c.eval.get("offset", 0)))
            R_init = np.array([init[n]["success"] for n in eval_names])
        for t in range(start, T):
            def log_fn(step: int, values: dict, _t=t) -> None:
                if logger is not None:
                    for k, v in values.items():
                        logger.log_scalar(k, v, step=step0 + step)

            policy, stats = learn_task(cfg, t, datasets[t], policy, method, replay, log_fn)
            step0 += stats.get("steps", 0) + stats.get("extra_steps", 0)
            stats = {"task": tasks[t], **{k: float(v) for k, v in stats.items()}}
            task_stats.append(stats)

            episodes = eval_episodes(c, last=t == T - 1)
            if episodes > 0:
                with seeded(cfg.seed, "eval", t):
                    ev = evaluate(policy, method, runner, specs, episodes, progress=c.progress, tasks=tasks,
                                  offset=int(c.eval.get("offset", 0)))
                for j, name in enumerate(eval_names):
                    for k in MATRICES:
                        mats[k][t, j] = ev[name][k]
                    if "gate_weights" in ev[name]:
                        gates.setdefault(name, []).append(
                            {"after_task": t, "weights": ev[name]["gate_weights"], "entropy": ev[name]["gate_entropy"],
                             "argmax_share": ev[name]["gate_argmax_share"]})
                _log_eval(logger, t, ev, eval_names, mats["success"], tasks)
                atomic_write_text(out / f"episodes_task_{t}.json", json.dumps({n: ev[n]["episodes_detail"] for n in eval_names}))
            # Checkpoint first, then results: a results.json row always has its checkpoint, and the
            # checkpoint holds the same record, so resuming after a kill between the two rebuilds it.
            record = to_json(results(complete=t == T - 1), indent=1)
            save_checkpoint(ckpt_dir / f"task_{t}.pt", task=t, identity=json.dumps(identity),
                            policy=policy_state(policy, range(t + 1), obs_dim, action_dim),
                            method=method.state_dict(), replay=replay_state(replay), results=record)
            atomic_write_text(out / RESULTS, record)
            atomic_write_text(out / "success_matrix.csv", _matrix_csv(eval_names, tasks, mats["success"]))
            print(f"task {t} ({tasks[t]}) trained: {stats['steps']:.0f} steps, loss_bc {stats.get('loss_bc', float('nan')):.4f}; "
                  + ", ".join(f"{n} {mats['success'][t, j]:.2f}" for j, n in enumerate(eval_names)))

    final = results(complete=True)
    atomic_write_text(out / RESULTS, to_json(final, indent=1))
    atomic_write_text(out / "success_matrix.csv", _matrix_csv(eval_names, tasks, mats["success"]))
    print(f"\n{cfg.method.name} on {backend}, seed {cfg.seed}: success matrix R[t, j] ({c.eval.episodes} held-out "
          f"episodes each, {eval_episodes(c, last=True)} after the last task)")
    print(format_matrix(eval_names, tasks, mats["success"]))
    print("  ".join(f"{k} {v:.3f}" for k, v in final["metrics"].items() if v is not None))
    print(f"results: {out / RESULTS}")
    if logger is not None and hasattr(logger, "experiment") and hasattr(logger.experiment, "flush"):
        logger.experiment.flush()
    return final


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


def _last_finished(ckpt_dir: Path, T: int) -> int:
    """The last task index whose checkpoint exists (−1: none)."""
    done = -1
    for t in range(T):
        if (ckpt_dir / f"task_{t}.pt").is_file():
            done = t
        else:
            break
    return done


def read_results(path: Path) -> dict | None:
    """A ``results.json`` (``None`` when there is none).

    Raises:
        CheckpointError: naming the file when it is not valid JSON, with what to do.
    """
    if not path.is_file():
        return None
    try:
        prev = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path} is not valid JSON ({exc}); delete it: rerunning rebuilds it from "
                              f"{path.parent / 'checkpoints'} (or starts over if there are none)") from exc
    if not isinstance(prev, dict):
        raise CheckpointError(f"{path} does not hold a results record; delete it: rerunning rebuilds it from "
                              f"{path.parent / 'checkpoints'}")
    return prev


def _check_identity(path: Path, prev: dict | None, identity: dict) -> None:
    now = json.loads(json.dumps(identity))
    if prev is not None and prev != now:
        diff = sorted(k for k in set(prev) | set(now) if prev.get(k) != now.get(k))
        raise ConfigError(
            f"{path} was written by a run with a different config (differs in: {', '.join(diff)}); "
            "set `continual.out_dir` to a new folder, or delete that folder to start over")


def _check_same_run(out: Path, identity: dict) -> None:
    """Refuses to resume a folder written by a different config (it would mix two runs' results)."""
    path = out / RESULTS
    prev = read_results(path)
    if prev is not None:
        _check_identity(path, prev.get("identity"), identity)
