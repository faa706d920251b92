"""``stage=case_generalization``: the dynamic progressive optimization loop on ``urban`` (paper §IV-C).

    python train.py +experiment=case_generalization -m seed=0,1,2        # mope, er, ewc, finetune
    python -m mope.report runs/continual/case_generalization             # Fig. 4

The recipe, in order:

1. **Stream.** Train the method on the scenario-adaptation stream ``tasks.order`` with
   :func:`mope.continual.run_continual` (results in ``<out>/stream``; it resumes by itself).
2. **Iteration k = 0 … N** (``case_generalization.iterations`` = N): evaluate π_k closed-loop on
   ``urban``'s held-out eval seeds (Fig. 4's success at iteration k; iteration 0 is before any
   urban data). For k < N, play π_k on ``probe_episodes`` seeds drawn from urban's *train* seeds
   (never the eval seeds) and keep the failure cases: episodes that crashed, left the road or timed
   out, with the states π_k visited in them.
3. **Data aggregation (DAgger-style).** The labeler labels the failure states with its mean action
   and its pre-tanh Gaussian (``action_loc`` / ``action_scale``), and also drives the failure seeds
   itself; both sets of labelled states form the new task dataset W_{k+1}.
4. **Learning.** The method learns W_{k+1} as the continual loop learns a task
   (:func:`mope.continual.learn_task`: ``before_task`` — MoPE adds an expert —, W̃ with the
   reservoir of earlier data, ``fit_task``, ``after_task``, the reservoir update) → π_{k+1}.

The labeler (``case_generalization.labeler``) is, by default (``shipped``), the shipped SAC experts
of the stream's scenario kinds routed by route segment (:class:`RoutedLabeler`): every state is
labelled, and every step of the labeler's own drive is taken, by the expert of the part of the route
it is on (the env's ``segment`` info: highway-env's urban seed is one layout, MetaDrive's urban route
is three blocks and the segment is the block the ego drives on or towards). A single policy.pt path
instead labels every state with one expert, e.g. one trained on urban itself
(``python train.py stage=expert scenario=urban``); a mapping ``{kind: policy.pt}`` routes to other experts.

Files in the run folder (``continual.out_dir``, ``experiment_name: case_generalization``):
``results.json`` (``mope-continual-v1``: the tasks are the urban iterations, the evaluation scenario
is ``urban``, ``initial`` is iteration 0; plus the ``iterations`` list of Fig. 4),
``checkpoints/iter_<k>.pt`` (π_k, the method's state and the reservoir; a rerun resumes at the
first missing one), ``datasets/W_<k>.pt`` (each aggregated dataset, with the ``seed`` and ``source`` of every
row: 0 = a state π visited, 1 = a state the labeler visited, and its ``segment``), ``episodes_iter_<k>.json`` and, for
Fig. 7, ``fig7/`` with top-down renders of iteration-0 failure cases under π_0 and π_N.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict

from mope import safe_io
from mope.config import ConfigError, require, to_container
from mope.continual import (PolicyActor, _check_same_run, evaluate, learn_task, load_checkpoint, make_datasets,
                            make_method, make_replay, output_dir, policy_state, replay_state, restore_data_state,
                            restore_policy, run_continual, save_checkpoint, to_json)
from mope.envs.scenarios import KINDS, ScenarioSpec, scenario_from_config
from mope.errors import CheckpointError
from mope.eval import EpisodeResult, EpisodeRunner
from mope.experts.evaluate import ExpertActor
from mope.experts.checkpoint import file_sha256, load_policy
from mope.io import atomic_write, atomic_write_text
from mope.seeding import seeded

RESULTS = "results.json"
#: What a case-generalization iteration records of its evaluation (the report's Fig. 4 reads ``success``).
OUTCOMES = ("success", "crash", "out_of_road", "timeout", "route_completion", "return_")
#: ``source`` values of W_k's rows.
POLICY_STATE, LABELER_STATE = 0, 1
#: The format of ``datasets/W_<k>.pt`` (tensors only, loaded with ``weights_only=True``).
AGGREGATED_FORMAT = "mope-aggregated-dataset-v1"


def save_aggregated(path: Path, w: TensorDict) -> Path:
    """Writes W_k (:func:`aggregate`) as tensors, atomically."""
    return safe_io.save(path, {"format": AGGREGATED_FORMAT, "data": w}, what=path.name)


def load_aggregated(path: str | Path) -> TensorDict:
    """Reads a W_k written by :func:`save_aggregated` (``weights_only``: a file holding code is refused).

    Raises:
        CheckpointError: naming the file when it is unreadable, holds code, or is of another format.
    """
    path = Path(path)
    fix = f"delete it and the checkpoints from its iteration on ({path.parent.parent / 'checkpoints'}) to redo them"
    obj = safe_io.load(path, "aggregated dataset", fix)
    if not isinstance(obj, dict) or obj.get("format") != AGGREGATED_FORMAT or not isinstance(obj.get("data"), TensorDict):
        raise CheckpointError(f"aggregated dataset {path} is not in format {AGGREGATED_FORMAT!r}; {fix}")
    return obj["data"]


# ------------------------------------------------------------------------------ the loop's parts
def check_config(cfg: DictConfig) -> None:
    """Validates ``case_generalization``; raises :class:`ConfigError` naming the key."""
    cg = cfg.get("case_generalization")
    if cg is None:
        raise ConfigError("config key `case_generalization` is missing: run this stage through its experiment, "
                          "`python train.py +experiment=case_generalization` (or case_generalization_quick)")
    require(cg.scenario in cfg.scenarios, "case_generalization.scenario",
            f"{cg.scenario!r} is not one of {list(cfg.scenarios.keys())}")
    require(cg.scenario not in cfg.tasks.order, "case_generalization.scenario",
            f"{cg.scenario!r} is also in tasks.order; the case scenario must be new to the stream")
    for key in ("iterations", "eval_episodes", "probe_episodes"):
        v = cg[key]
        require(isinstance(v, int) and not isinstance(v, bool) and v > 0, f"case_generalization.{key}",
                f"got {v!r}; it must be a positive integer")
    require(isinstance(cg.renders, int) and cg.renders >= 0, "case_generalization.renders",
            f"got {cg.renders!r}; it must be an integer >= 0 (0: no renders)")
    require(cfg.env.backend != "toy" or cg.renders == 0, "case_generalization.renders",
            f"got {cg.renders}; the toy env draws no frames, set case_generalization.renders=0")
    require(isinstance(cg.num_workers, int) and not isinstance(cg.num_workers, bool) and cg.num_workers >= 0,
            "case_generalization.num_workers", f"got {cg.num_workers!r}; it must be an integer >= 0 (0: in this process)")
    w = cg.failure_window
    require(w is None or (isinstance(w, int) and w > 0), "case_generalization.failure_window",
            f"got {w!r}; use null (every visited state) or a positive number of final steps")
    spec = scenario_from_config(cfg, cg.scenario)
    require(cg.probe_episodes <= spec.train_seeds.num, "case_generalization.probe_episodes",
            f"{cg.probe_episodes} probes asked but scenarios.{spec.name}.train_seeds holds {spec.train_seeds.num}")
    require(cg.eval_episodes <= spec.eval_seeds.num, "case_generalization.eval_episodes",
            f"{cg.eval_episodes} episodes asked but scenarios.{spec.name}.eval_seeds holds {spec.eval_seeds.num}")
    labeler_paths(cfg)


def probe_seeds(spec: ScenarioSpec, n: int, seed: int, iteration: int) -> list[int]:
    """``n`` distinct seeds of ``spec``'s *train* range for the probes of ``iteration`` (run seed
    and iteration seed the draw; the held-out eval seeds are never drawn)."""
    rng = np.random.default_rng([int(seed), int(iteration)])
    picks = rng.choice(spec.train_seeds.num, size=n, replace=False)
    return sorted(int(spec.train_seeds.start + p) for p in picks)


def is_failure(result: EpisodeResult) -> bool:
    """A failure case: the episode crashed, left the road or timed out."""
    return bool(result.crash or result.out_of_road or result.timeout)


class Labeler(ExpertActor):
    """One expert that labels failure states (mean action and its pre-tanh Gaussian) and drives
    failure seeds itself (as an :class:`~mope.eval.Actor`: its mean action)."""

    def __init__(self, path: str | Path):
        super().__init__(load_policy(path)[0])

    @torch.no_grad()
    def label(self, observations: torch.Tensor, segments: Sequence[str | None] | None = None) -> TensorDict:
        """The dataset rows of ``observations`` ``[n, obs_dim]``: the labeler's mean ``action`` and
        ``action_loc`` / ``action_scale``, the keys of an expert dataset (``segments`` is ignored)."""
        obs = torch.as_tensor(observations, dtype=torch.float32)
        _, mean, loc, scale = self.net(obs)
        return TensorDict(observation=obs, action=mean, action_loc=loc, action_scale=scale, batch_size=[len(obs)])


class RoutedLabeler:
    """The scenario experts as one labeler: each state goes to the expert of the route segment it was
    seen on (the env's ``segment`` info, :data:`mope.envs.layout.SEGMENT_KEY`: on ``urban``,
    highway-env's layout of the seed, MetaDrive's block the ego drives on or towards).

    This is the paper's "SAC experts label the failure states" with the experts that exist: one per
    scenario kind. As an :class:`~mope.eval.Actor` it drives with the expert of the current segment.

    Args:
        paths: ``{segment kind: policy.pt}``, e.g. the shipped ``experts/<backend>/<kind>/policy.pt``.
        key: the config key the paths came from (for error messages).
    """

    def __init__(self, paths: dict[str, str | Path], key: str = "case_generalization.labeler"):
        if not paths:
            raise ConfigError(f"config key `{key}`: the mapping is empty; give one policy.pt per segment kind")
        self.key = key
        self.paths = {str(k): str(v) for k, v in paths.items()}
        self.experts = {k: ExpertActor(load_policy(v)[0]) for k, v in self.paths.items()}
        self._segment: dict[int, str | None] = {}

    def _expert(self, segment: str | None) -> ExpertActor:
        if segment not in self.experts:
            raise ConfigError(f"config key `{self.key}`: no expert for segment {segment!r} (experts for "
                              f"{sorted(self.experts)}); add one, or use a single policy.pt for every state")
        return self.experts[segment]

    @torch.no_grad()
    def label(self, observations: torch.Tensor, segments: Sequence[str | None] | None = None) -> TensorDict:
        """As :meth:`Labeler.label`, each row labelled by the expert of its ``segments`` entry."""
        obs = torch.as_tensor(observations, dtype=torch.float32)
        if segments is None or len(segments) != len(obs):
            raise ValueError(f"a routed labeler needs one segment per observation (got "
                             f"{None if segments is None else len(segments)} for {len(obs)})")
        out = {}
        for kind in dict.fromkeys(segments):
            rows = torch.as_tensor([i for i, s in enumerate(segments) if s == kind])
            _, mean, loc, scale = self._expert(kind).net(obs[rows])
            for name, v in (("action", mean), ("action_loc", loc), ("action_scale", scale)):
                if name not in out:
                    out[name] = torch.empty(len(obs), v.shape[-1], dtype=v.dtype)
                out[name][rows] = v
        return TensorDict(observation=obs, **out, batch_size=[len(obs)])

    def observe_segment(self, slot: int, segment: str | None) -> None:
        self._segment[slot] = segment

    @torch.no_grad()
    def act(self, obs: np.ndarray, slots) -> np.ndarray:
        rows = [self._expert(self._segment.get(s)).act(obs[i : i + 1], [s]) for i, s in enumerate(slots)]
        return np.concatenate(rows)

    def begin_episode(self, slot: int) -> None:
        self._segment.pop(slot, None)

    def end_episode(self, slot: int, result: EpisodeResult) -> None:
        pass


def shipped_paths(backend: str, kinds, key: str) -> dict[str, str]:
    """``{kind: experts/<backend>/<kind>/policy.pt}`` of the shipped experts; a missing one raises a
    :class:`ConfigError` naming ``key``."""
    from mope.experts.datasets import shipped_expert

    paths = {k: shipped_expert(backend, k) for k in kinds}
    for k, path in paths.items():
        if not path.is_file():
            raise ConfigError(f"config key `{key}`: the shipped {k} expert {path} is missing; train it "
                              f"(`python train.py stage=expert scenario={k} env={backend}`, then `stage=expert_select`)")
    return {k: str(v) for k, v in paths.items()}


def labeler_paths(cfg: DictConfig) -> dict[str, str]:
    """``case_generalization.labeler`` as ``{segment kind or "*": policy.pt}``.

    ``shipped`` (the default): the shipped expert ``experts/<backend>/<kind>/policy.pt`` of every
    scenario kind in ``tasks.order``; a mapping ``{kind: path}``: those experts; a path: one SAC
    policy for every state (``"*"``).
    """
    value = cfg.case_generalization.labeler
    key = "case_generalization.labeler"
    if OmegaConf.is_dict(value) or isinstance(value, dict):
        paths = {str(k): str(v) for k, v in dict(value).items()}
    elif isinstance(value, str) and value == "shipped":
        kinds = dict.fromkeys(scenario_from_config(cfg, t).kind for t in cfg.tasks.order)
        paths = shipped_paths(cfg.env.backend, kinds, key)
    elif isinstance(value, str):
        paths = {"*": value}
    else:
        raise ConfigError(f"config key `{key}`: got {value!r}; use `shipped`, a policy.pt path or a "
                          f"mapping {{segment kind: policy.pt}}")
    for kind, path in paths.items():
        if not Path(path).is_file():
            where = f"{key}.{kind}" if OmegaConf.is_dict(value) or isinstance(value, dict) else key
            raise ConfigError(f"config key `{where}`: {path} does not exist; train that expert "
                              f"(`python train.py stage=expert scenario=<kind> env={cfg.env.backend}`, then "
                              f"`stage=expert_select`) or point the key at another SAC policy.pt")
    return paths


def make_labeler(cfg: DictConfig) -> Labeler | RoutedLabeler:
    """The labeler ``case_generalization.labeler`` names (see :func:`labeler_paths`)."""
    paths = labeler_paths(cfg)
    return Labeler(paths["*"]) if set(paths) == {"*"} else RoutedLabeler(paths)


def segment_code(segment: str | None) -> int:
    """W_k's ``segment`` column: the index of the row's segment kind in :data:`mope.envs.scenarios.KINDS`
    (-1: none reported)."""
    return KINDS.index(segment) if segment in KINDS else -1


def aggregate(failures: Sequence[EpisodeResult], labeler_runs: Sequence[EpisodeResult], labeler: Labeler | RoutedLabeler,
              window: int | None = None) -> TensorDict:
    """W_k: the labelled states of the policy's failure episodes and of the labeler's own episodes on
    the same seeds, with each row's ``seed``, ``source`` (:data:`POLICY_STATE` / :data:`LABELER_STATE`)
    and ``segment`` (:func:`segment_code`: which kind's expert a routed labeler used).

    Args:
        failures: the policy's failure episodes (``record_observations=True``; a routed labeler
            also reads their ``segments``).
        labeler_runs: the labeler's episodes on the failure seeds (``record_observations=True``).
        labeler: labels every state.
        window: keep only the last ``window`` states of each failure episode (``None``: all).
    """
    parts = []
    for source, runs in ((POLICY_STATE, failures), (LABELER_STATE, labeler_runs)):
        for r in runs:
            keep = slice(None) if (window is None or source == LABELER_STATE) else slice(-window, None)
            obs, segs = r.observations[keep], (None if r.segments is None else r.segments[keep])
            td = labeler.label(torch.as_tensor(np.asarray(obs)), segs)
            td.set("seed", torch.full((len(td),), r.scenario_seed, dtype=torch.int64))
            td.set("source", torch.full((len(td),), source, dtype=torch.int64))
            td.set("segment", torch.as_tensor([segment_code(x) for x in segs] if segs is not None else [-1] * len(td),
                                              dtype=torch.int64))
            parts.append(td)
    return torch.cat(parts) if parts else TensorDict({}, batch_size=[0])


# ----------------------------------------------------------------------------------------- renders
def render_case(policy, method, spec: ScenarioSpec, seed: int, step: int, backend: str, env_cfg: dict,
                split: str = "train") -> tuple[np.ndarray, dict]:
    """Replays ``seed`` with the policy in this process up to ``step`` (or the episode's end) and
    returns the top-down RGB frame there and the episode's outcome at that point."""
    from mope.envs.factory import make_gym_env

    env = make_gym_env(spec, backend=backend, split=split, env_cfg=env_cfg)
    try:
        policy.eval()
        method.begin_eval(policy)
        actor = PolicyActor(policy, method)
        actor.begin_episode(0)
        obs, _ = env.reset(options={"scenario_seed": int(seed)})
        info, t = {}, 0
        while t < step:
            action = actor.act(np.asarray(obs, dtype=np.float32)[None], [0])[0]
            obs, _, terminated, truncated, info = env.step(action)
            t += 1
            if terminated or truncated:
                break
        frame = np.asarray(env.render())
    finally:
        env.close()
        policy.train()
    outcome = {k: bool(info.get(k, False)) for k in ("success", "crash", "out_of_road", "timeout")}
    return frame, {"seed": int(seed), "step": t, **outcome}


def write_png(path: Path, frame: np.ndarray) -> Path:
    """Writes an RGB frame as a PNG, atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return atomic_write(path, lambda tmp: plt.imsave(tmp, frame, format="png"))


def write_renders(out: Path, cases: Sequence[dict], before, after, method_before, method_after,
                  spec: ScenarioSpec, backend: str, env_cfg: dict) -> list[dict]:
    """Fig. 7: each iteration-0 failure case under π_0 (at its failure step) and under π_N (at the
    same step), as ``fig7/seed=<s>_before.png`` / ``_after.png`` and ``fig7/cases.json``."""
    rows = []
    for case in cases:
        row = {"seed": case["seed"], "failure_step": case["length"]}
        for when, policy, method in (("before", before, method_before), ("after", after, method_after)):
            frame, outcome = render_case(policy, method, spec, case["seed"], case["length"], backend, env_cfg)
            write_png(out / "fig7" / f"seed={case['seed']}_{when}.png", frame)
            row[when] = outcome
        rows.append(row)
    atomic_write_text(out / "fig7" / "cases.json", json.dumps(rows, indent=1))
    return rows


# -------------------------------------------------------------------------------------- the loop
def _iteration_row(k: int, ev: dict, data_info: dict | None) -> dict:
    row = {"iteration": k, **{key: ev[key] for key in OUTCOMES}, "episodes": ev["episodes"]}
    if "gate_weights" in ev:
        row["gate_weights"], row["gate_entropy"] = ev["gate_weights"], ev["gate_entropy"]
        row["gate_argmax_share"] = ev.get("gate_argmax_share")
    row.update(data_info or {"trained": False, "failure_cases": None, "dataset_size": None})
    return row


def _last_done(ckpt_dir: Path, n: int) -> int:
    done = -1
    for k in range(n + 1):
        if not (ckpt_dir / f"iter_{k}.pt").is_file():
            break
        done = k
    return done


def run_case_generalization(cfg: DictConfig, run_dir: Path) -> dict:
    """Runs the stream, then the urban iterations for ``cfg.method``; returns what ``results.json`` holds."""
    check_config(cfg)
    cg, c = cfg.case_generalization, cfg.continual
    N = int(cg.iterations)
    out = output_dir(cfg, run_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_dir, data_dir = out / "checkpoints", out / "datasets"
    ckpt_dir.mkdir(exist_ok=True)
    spec = scenario_from_config(cfg, cg.scenario)
    env_cfg = to_container(cfg.env)
    backend = env_cfg.pop("backend")
    stream_tasks = list(cfg.tasks.order)
    T = len(stream_tasks)
    tasks = [f"{spec.name}_{k}" for k in range(1, N + 1)]
    identity = {"stream": stream_tasks, "scenario": spec.to_dict(), "method": to_container(cfg.method),
                "policy": to_container(cfg.policy), "replay": to_container(cfg.replay),
                "continual": {k: v for k, v in to_container(c).items() if k not in ("out_dir", "progress")},
                "case_generalization": {k: v for k, v in to_container(cg).items() if k not in ("renders",)},
                "labeler_sha256": {k: file_sha256(v) for k, v in labeler_paths(cfg).items()}, "env": to_container(cfg.env), "seed": int(cfg.seed)}
    _check_same_run(out, identity)

    # 1. The stream (its own folder; run_continual resumes it or returns at once when it is done).
    stream_cfg = cfg.copy()
    OmegaConf.update(stream_cfg, "continual.out_dir", str(out / "stream"))
    OmegaConf.update(stream_cfg, "experiment_name", f"{cfg.get('experiment_name', 'default')}_stream")
    stream = run_continual(stream_cfg, run_dir)
    datasets = make_datasets(cfg, stream_tasks)
    labeler = make_labeler(cfg)

    method, replay = make_method(cfg), make_replay(cfg)
    start = _last_done(ckpt_dir, N) + 1
    if start == 0:
        path = out / "stream" / "checkpoints" / f"task_{T - 1}.pt"
        state = load_checkpoint(path)
        iterations: list[dict] = []
    else:
        # The checkpoint holds the results record of its iteration: a kill between it and
        # results.json (or a missing results.json) loses nothing.
        path = ckpt_dir / f"iter_{start - 1}.pt"
        state = load_checkpoint(path, identity)
        iterations = json.loads(state["results"])["iterations"][:start]
        print(f"resuming {out} at iteration {start}")
    policy = restore_policy(cfg, state["policy"], path)
    grown = list(state["policy"]["grown"])
    obs_dim, action_dim = state["policy"]["obs_dim"], state["policy"]["action_dim"]
    method.load_state_dict(state["method"])
    finished = list(enumerate(datasets))
    for row in iterations:
        if row.get("trained"):
            w = load_aggregated(data_dir / f"W_{row['iteration']}.pt")
            finished.append((T + row["iteration"] - 1, w.select(*_TRAIN_KEYS)))
    restore_data_state(method, replay, finished, state.get("replay"))

    def results(complete: bool) -> dict:
        succ = [it["success"] for it in iterations]
        mats = {k: [[iterations[k_ + 1][k]] if k_ + 1 < len(iterations) else [None] for k_ in range(N)]
                for k in OUTCOMES}
        gates = {spec.name: [{"after_task": it["iteration"] - 1, "weights": it["gate_weights"],
                              "entropy": it["gate_entropy"]} for it in iterations[1:] if "gate_weights" in it]}
        return {
            "format": "mope-continual-v1", "complete": complete, "method": cfg.method.name, "label": str(cfg.get("label") or cfg.method.name),
            "policy": cfg.policy.name, "seed": int(cfg.seed), "backend": backend, "tasks": tasks,
            "task_order": cfg.tasks.get("name", "custom"), "experiment": cfg.get("experiment_name", "default"),
            "eval_scenarios": [spec.name], "eval_episodes": int(cg.eval_episodes), "matrices": mats,
            "initial": {"success": succ[:1]} if succ else None, "metrics": {}, "gates": gates if gates[spec.name] else {},
            "task_stats": [it["train_stats"] for it in iterations[1:] if it.get("train_stats")],
            "iterations": iterations, "stream": {"results": str(out / "stream" / RESULTS), "tasks": stream_tasks,
                                                 "final_success": (stream.get("matrices") or {}).get("success", [[]])[-1]},
            "identity": identity,
        }

    with EpisodeRunner(backend, env_cfg, int(cg.num_workers)) as runner:
        for k in range(start, N + 1):
            data_info = None
            if k > 0:
                # π_{k-1}'s failure cases on train seeds → W_k → π_k.
                seeds = probe_seeds(spec, int(cg.probe_episodes), int(cfg.seed), k)
                method.begin_eval(policy)
                policy.eval()
                with seeded(cfg.seed, "eval", "probe", k):
                    probes = runner.run(PolicyActor(policy, method), [(spec, s) for s in seeds], record_observations=True,
                                        split="train", progress=c.progress, desc=f"probe {spec.name} {k}")
                policy.train()
                failures = [r for r in probes if is_failure(r)]
                driven = runner.run(labeler, [(spec, r.scenario_seed) for r in failures], record_observations=True,
                                    split="train", progress=c.progress, desc=f"labeler {spec.name} {k}")
                w = aggregate(failures, driven, labeler, cg.failure_window)
                data_info = {"trained": len(w) > 0, "probe_seeds": seeds, "probe_success": float(np.mean([r.success for r in probes])),
                             "failure_cases": len(failures),
                             "failure_seeds": [r.scenario_seed for r in failures],
                             "failures": [dict(seed=r.scenario_seed, length=r.length, crash=r.crash,
                                               out_of_road=r.out_of_road, timeout=r.timeout) for r in failures],
                             "dataset_size": len(w), "policy_states": int((w["source"] == POLICY_STATE).sum()) if len(w) else 0,
                             "labeler_states": int((w["source"] == LABELER_STATE).sum()) if len(w) else 0,
                             "labeler_success": float(np.mean([r.success for r in driven])) if driven else None}
                if len(w):
                    save_aggregated(data_dir / f"W_{k}.pt", w)
                    policy, stats = learn_task(cfg, T + k - 1, w.select(*_TRAIN_KEYS), policy, method, replay)
                    grown.append(T + k - 1)
                    data_info["train_stats"] = {"task": tasks[k - 1], **{s: float(v) for s, v in stats.items()}}
            with seeded(cfg.seed, "eval", "case", k):
                ev = evaluate(policy, method, runner, [spec], int(cg.eval_episodes), progress=c.progress)[spec.name]
            atomic_write_text(out / f"episodes_iter_{k}.json", json.dumps(ev["episodes_detail"]))
            iterations.append(_iteration_row(k, ev, data_info))
            # Checkpoint first, then results: an iterations entry always has its checkpoint, and
            # the checkpoint holds the same record.
            record = to_json(results(complete=False), indent=1)
            save_checkpoint(ckpt_dir / f"iter_{k}.pt", iteration=k, identity=json.dumps(identity),
                            policy=policy_state(policy, grown, obs_dim, action_dim), method=method.state_dict(),
                            replay=replay_state(replay), results=record)
            atomic_write_text(out / RESULTS, record)
            print(f"iteration {k}: {spec.name} success {ev['success']:.2f} over {ev['episodes']} held-out episodes"
                  + ("" if data_info is None else f"; trained on {data_info['dataset_size']} states from "
                     f"{data_info['failure_cases']}/{cg.probe_episodes} failure cases"))

    final = results(complete=True)
    if int(cg.renders) > 0 and N > 0 and iterations[1].get("failures"):
        first = load_checkpoint(ckpt_dir / "iter_0.pt", identity)
        before_method = make_method(cfg)
        before_method.load_state_dict(first["method"])
        before = restore_policy(cfg, first["policy"], ckpt_dir / "iter_0.pt")
        final["renders"] = write_renders(out, iterations[1]["failures"][: int(cg.renders)], before, policy,
                                         before_method, method, spec, backend, env_cfg)
    atomic_write_text(out / RESULTS, to_json(final, indent=1))
    print(f"\n{cfg.method.name} on {backend}, seed {cfg.seed}: {spec.name} success per iteration "
          + ", ".join(f"{it['iteration']}: {it['success']:.2f}" for it in iterations))
    print(f"results: {out / RESULTS}")
    return final


#: The keys of W_k that training reads (those of every expert dataset).
_TRAIN_KEYS = ("observation", "action", "action_loc", "action_scale")
