"""``stage=case_generalization``: the dynamic progressive optimization loop on ``urban`` (paper §IV-C).

    python train.py +experiment=case_generalization -m seed=0,1,2        # mope, er, ewc, finetune
    python -m mope.report runs/continual/case_generalization             # Fig. 4

The recipe, in order:

1. **Stream.** Train the method on the scenario-adaptation stream ``tasks.order`` with
   :func:`mope.continual.run_continual` (results in ``<out>/stream``; it resumes by itself):
   :func:`run_stream`, in :func:`prepare`.
2. **Iteration k = 0 … N** (``case_generalization.iterations`` = N): evaluate π_k closed-loop on
   ``urban``'s held-out eval seeds (Fig. 4's success at iteration k; iteration 0 is before any
   urban data). For k < N, play π_k on ``probe_episodes`` seeds drawn from urban's *train* seeds
   (never the eval seeds) and keep the failure cases: episodes that crashed, left the road or timed
   out, with the states π_k visited in them.
3. **Data aggregation (DAgger-style).** The labeler labels the failure states with its mean action
   and its pre-tanh Gaussian (``action_loc`` / ``action_scale``), and also drives the failure seeds
   itself; both sets of labelled states form the new task dataset W_{k+1}.
4. **Learning.** The method learns W_{k+1} as the continual loop learns a task
   (:func:`mope.stream_steps.learn_task`: ``before_task`` — MoPE adds an expert —, W̃ with the
   reservoir of earlier data, ``fit_task``, ``after_task``, the reservoir update) → π_{k+1}.
   Steps 2–4 are :func:`improve` and :func:`evaluate_iteration`; :func:`write_iteration` writes
   the checkpoint, then the record (:class:`mope.results.Results`), after each iteration.

The labeler (``case_generalization.labeler``) is, by default (``shipped``), the shipped SAC experts
of the stream's scenario kinds routed by route segment (:class:`~mope.experts.labelers.RoutedLabeler`): every state is
labelled, and every step of the labeler's own drive is taken, by the expert of the part of the route
it is on (the env's ``segment`` info: highway-env's urban seed is one layout, MetaDrive's urban route
is three blocks and the segment is the block the ego drives on or towards). A single policy.pt path
instead labels every state with one expert, e.g. one trained on urban itself
(``python train.py stage=expert scenario=urban``); a mapping ``{kind: policy.pt}`` routes to other experts.
``scripted`` (MetaDrive, highway-env) is the backend's privileged scripted driver with the gap-acceptance rule of
``case_generalization.gap_acceptance.<backend>`` (:class:`~mope.experts.labelers.ScriptedLabeler`): it needs the
live simulator, so its labels are taken online, in every state of the probe episodes (the runner's
``privileged_label``), and it drives the failure seeds with the same labels.

Files in the run folder (``continual.out_dir``, ``experiment_name: case_generalization``):
``results.json`` (``mope-continual-v1``: the tasks are the urban iterations, the evaluation scenario
is ``urban``, ``initial`` is iteration 0; plus the ``iterations`` list of Fig. 4),
``checkpoints/iter_<k>.pt`` (π_k, the method's state and the reservoir; a rerun resumes at the
first missing one), ``datasets/W_<k>.pt`` (each aggregated dataset, with the ``seed`` and ``source`` of every
row: 0 = a state π visited, 1 = a state the labeler visited, and its ``segment``), ``episodes_iter_<k>.json``,
``labeler_eval.json`` (the labeler itself on the same held-out episodes, :func:`evaluate_labeler`) and, for
Fig. 7, ``fig7/`` with top-down renders of iteration-0 failure cases under π_0 and π_N. Each iteration row also holds
``label_error``, π_k's error on every W_j learnt so far (:func:`label_errors`: forgetting across iterations).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict

from mope import safe_io
from mope.config import ConfigError, protocol_name, require, to_container
from mope.continual import run_continual
from mope.envs.scenarios import ScenarioSpec, scenario_from_config
from mope.errors import CheckpointError
from mope.envs.yielding import GapAcceptance
from mope.eval import EpisodeResult, EpisodeRunner, episode_details, eval_jobs, summarize
from mope.experts.checkpoint import file_sha256
from mope.experts.labelers import (LABELER_STATE, POLICY_STATE, Labeler, RoutedLabeler, ScriptedLabeler, aggregate,
                                   shipped_paths)
from mope.io import atomic_write, atomic_write_text
from mope.results import (CHECKPOINTS_DIR, OUTCOMES, RESULTS_FILE, Checkpoints, Results, check_same_run,
                          dataset_keys, learner_identity, load_checkpoint, output_dir)
from mope.seeding import seeded
from mope.stream_state import make_method, make_replay, policy_state, replay_state, restore_data_state, restore_policy
from mope.stream_steps import PolicyActor, episode_cost, evaluate, learn_task, make_datasets, measured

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
    v = cg.get("earlier_iterations", "reservoir")
    require(v in EARLIER_ITERATIONS, "case_generalization.earlier_iterations",
            f"got {v!r}; use `reservoir` (the reservoir's sample of W_1 … W_(k-1), Algorithm 1) or `all` (every earlier "
            "W_j in full, DAgger's aggregate)")
    v = cg.get("eval_labeler", True)
    require(isinstance(v, bool), "case_generalization.eval_labeler",
            f"got {v!r}; use true (play the labeler on the held-out episodes once) or false")
    require(cfg.env.backend != "toy" or cg.renders == 0, "case_generalization.renders",
            f"got {cg.renders}; the toy env draws no frames, set case_generalization.renders=0")
    require(isinstance(cg.num_workers, int) and not isinstance(cg.num_workers, bool) and cg.num_workers >= 0,
            "case_generalization.num_workers", f"got {cg.num_workers!r}; it must be an integer >= 0 (0: in this process)")
    w = cg.failure_window
    require(w is None or (isinstance(w, int) and w > 0), "case_generalization.failure_window",
            f"got {w!r}; use null (every visited state) or a positive number of final steps")
    v = cg.get("labeler_min_speed")
    require(v is None or (isinstance(v, (int, float)) and not isinstance(v, bool) and 0 < v <= 1),
            "case_generalization.labeler_min_speed",
            f"got {v!r}; use null (keep every labeler state) or a speed feature in (0, 1], e.g. 0.02 (standstills)")
    spec = scenario_from_config(cfg, cg.scenario)
    require(cg.probe_episodes <= spec.train_seeds.num, "case_generalization.probe_episodes",
            f"{cg.probe_episodes} probes asked but scenarios.{spec.name}.train_seeds holds {spec.train_seeds.num}")
    require(cg.eval_episodes <= spec.eval_seeds.num, "case_generalization.eval_episodes",
            f"{cg.eval_episodes} episodes asked but scenarios.{spec.name}.eval_seeds holds {spec.eval_seeds.num}")
    make_labeler(cfg, load=False)


#: ``case_generalization.labeler`` for the privileged scripted driver.
SCRIPTED = "scripted"
#: The backends whose scripted driver takes a gap-acceptance rule (``env.unwrapped.scripted_action(gap_acceptance=...)``).
SCRIPTED_BACKENDS = ("metadrive", "highway")


def is_scripted(cfg: DictConfig) -> bool:
    """Whether ``case_generalization.labeler`` is the privileged scripted driver."""
    value = cfg.case_generalization.labeler
    return isinstance(value, str) and value == SCRIPTED


def scripted_rule(cfg: DictConfig) -> GapAcceptance:
    """The scripted labeler's rule, ``case_generalization.gap_acceptance.<env.backend>`` (fields of
    :class:`~mope.envs.yielding.GapAcceptance`); raises :class:`ConfigError` naming the key on a bad
    field, on a missing entry for the backend, or on a backend whose scripted driver takes no rule."""
    backend = cfg.env.backend
    if backend not in SCRIPTED_BACKENDS:
        raise ConfigError(f"config key `case_generalization.labeler`: `{SCRIPTED}` is the privileged scripted driver with a "
                          f"gap-acceptance rule, which the {backend} backend does not have (only {list(SCRIPTED_BACKENDS)}); "
                          "use `shipped`, a policy.pt path or a mapping {segment kind: policy.pt}")
    return GapAcceptance.from_config(scripted_rule_fields(cfg), f"case_generalization.gap_acceptance.{backend}")


def scripted_rule_fields(cfg: DictConfig) -> dict[str, Any]:
    """The fields ``case_generalization.gap_acceptance`` sets for ``env.backend``'s driver (the rest keep
    :class:`~mope.envs.yielding.GapAcceptance`'s defaults).

    Raises:
        ConfigError: naming the key when the entry is missing or the rule is given flat (a field name at the top).
    """
    rules = to_container(cfg.case_generalization.get("gap_acceptance") or {})
    backend = cfg.env.backend
    flat = sorted(k for k in rules if k not in SCRIPTED_BACKENDS)
    if flat:
        raise ConfigError(f"config key `case_generalization.gap_acceptance`: it holds one rule per backend "
                          f"({' / '.join(SCRIPTED_BACKENDS)}), not fields ({', '.join(flat)}); write "
                          f"`case_generalization.gap_acceptance.{backend}.{flat[0]}=...`")
    if backend not in rules:
        raise ConfigError(f"config key `case_generalization.gap_acceptance.{backend}` is missing: give the {backend} "
                          "driver's rule (`{}` for the defaults of mope.envs.yielding.GapAcceptance)")
    fields = rules[backend]
    if fields is not None and not isinstance(fields, dict):
        raise ConfigError(f"config key `case_generalization.gap_acceptance.{backend}`: give a mapping of "
                          f"GapAcceptance fields (got {fields!r})")
    return dict(fields or {})


def probe_seeds(spec: ScenarioSpec, n: int, seed: int, iteration: int) -> list[int]:
    """``n`` distinct seeds of ``spec``'s *train* range for the probes of ``iteration`` (run seed
    and iteration seed the draw; the held-out eval seeds are never drawn)."""
    rng = np.random.default_rng([int(seed), int(iteration)])
    picks = rng.choice(spec.train_seeds.num, size=n, replace=False)
    return sorted(int(spec.train_seeds.start + p) for p in picks)


def is_failure(result: EpisodeResult) -> bool:
    """A failure case: the episode crashed, left the road or timed out."""
    return bool(result.crash or result.out_of_road or result.timeout)


def labeler_paths(cfg: DictConfig) -> dict[str, str]:
    """``case_generalization.labeler`` as ``{segment kind or "*": policy.pt}``.

    ``shipped`` (the default): the shipped expert ``experts/<backend>/<kind>/policy.pt`` of every
    scenario kind in ``tasks.order``; a mapping ``{kind: path}``: those experts; a path: one SAC
    policy for every state (``"*"``); ``scripted``: none (``{}``, the driver is no file).
    """
    value = cfg.case_generalization.labeler
    key = "case_generalization.labeler"
    if is_scripted(cfg):
        return {}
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


def make_labeler(cfg: DictConfig, load: bool = True) -> Labeler | RoutedLabeler | ScriptedLabeler | None:
    """The labeler ``case_generalization.labeler`` names (see :func:`labeler_paths`; ``scripted``:
    :class:`~mope.experts.labelers.ScriptedLabeler` with :func:`scripted_rule`). With ``load=False``
    only the config is checked (no policy is read) and None is returned."""
    if is_scripted(cfg):
        rule = scripted_rule(cfg)
        return ScriptedLabeler(rule) if load else None
    paths = labeler_paths(cfg)
    if not load:
        return None
    return Labeler(paths["*"]) if set(paths) == {"*"} else RoutedLabeler(paths)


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
#: The keys of W_k that training reads (those of every expert dataset).
_TRAIN_KEYS = ("observation", "action", "action_loc", "action_scale")
#: ``case_generalization.earlier_iterations``: how W_1 … W_(k-1) enter iteration k's training set W̃_k.
#: ``reservoir`` (default, the paper's Algorithm 1): only through the reservoir's sample of history
#: (``replay.history_size`` rows shared with the stream's tasks); ``all``: every earlier W_j in full, beside W_k
#: (DAgger's aggregate D = D_1 ∪ … ∪ D_k), and the reservoir's sample as before.
EARLIER_ITERATIONS = ("reservoir", "all")


def training_set(run: "CaseRun", k: int, w: TensorDict) -> TensorDict:
    """The rows iteration ``k`` learns as its task: W_k's, and with ``earlier_iterations=all`` W_1 … W_(k-1)'s before
    them (read back from ``datasets/``, so a resumed run rebuilds the same set)."""
    rows = [w.select(*_TRAIN_KEYS)]
    if run.cfg.case_generalization.get("earlier_iterations", "reservoir") == "all":
        rows = [load_aggregated(run.data_dir / f"W_{it['iteration']}.pt").select(*_TRAIN_KEYS)
                for it in run.iterations if it.get("trained") and it["iteration"] < k] + rows
    return torch.cat(rows) if len(rows) > 1 else rows[0]


def case_identity(cfg: DictConfig, spec: ScenarioSpec) -> dict[str, Any]:
    """What decides a case-generalization run's results: the stream, the case scenario, the learner
    (:func:`mope.results.learner_identity`), the stream's dataset keys, ``case_generalization`` (but ``renders``,
    ``eval_labeler``, and ``gap_acceptance`` unless the labeler is ``scripted``, then its backend's entry only), the
    labeler's files (by sha256; the scripted labeler's whole rule instead), the env and the seed. Fields added since some runs were
    written are compared as :data:`mope.results.LATER_IDENTITY_FIELDS` says."""
    cg = cfg.case_generalization
    skip = ("renders", "eval_labeler") if is_scripted(cfg) else ("renders", "eval_labeler", "gap_acceptance")
    case = {k: v for k, v in to_container(cg).items() if k not in skip}
    if is_scripted(cfg):  # the backend's rule only (another backend's entry decides nothing here)
        case["gap_acceptance"] = scripted_rule_fields(cfg)
    ident = {"stream": list(cfg.tasks.order), "scenario": spec.to_dict(), **learner_identity(cfg),
             "datasets": dataset_keys(cfg, cfg.tasks.order),
             "case_generalization": case,
             "labeler_sha256": {k: file_sha256(v) for k, v in labeler_paths(cfg).items()},
             "env": to_container(cfg.env), "seed": int(cfg.seed)}
    if is_scripted(cfg):
        ident["labeler_rule"] = dataclasses.asdict(scripted_rule(cfg))
    return ident


@dataclass
class CaseRun:
    """One case-generalization run: where it writes, the stream it started from, the labeler, the
    learner and the iteration rows so far (``iterations[k]``: iteration k, Fig. 4)."""

    cfg: DictConfig
    out: Path
    checkpoints: Checkpoints
    spec: ScenarioSpec
    backend: str
    env_cfg: dict[str, Any]
    identity: dict[str, Any]
    #: The scenario-adaptation stream (``tasks.order``) and its results record.
    stream_tasks: list[str]
    stream: dict[str, Any]
    #: The record's tasks: ``<scenario>_<k>`` for the iterations k = 1 … N that learn.
    tasks: list[str]
    #: Where the aggregated datasets ``W_<k>.pt`` go.
    data_dir: Path
    labeler: Labeler | RoutedLabeler | ScriptedLabeler
    start: int
    policy: Any
    method: Any
    replay: Any
    grown: list[int]
    obs_dim: int
    action_dim: int
    iterations: list[dict] = field(default_factory=list)
    #: The labeler on the held-out episodes (:func:`evaluate_labeler`), once measured.
    labeler_eval: dict[str, Any] | None = None

    def results(self, complete: bool) -> Results:
        """The results record as it stands: the iterations as a one-column stream (``initial`` is
        iteration 0, row k−1 of each matrix is iteration k), plus the ``iterations`` list."""
        cfg, cg, its, name = self.cfg, self.cfg.case_generalization, self.iterations, self.spec.name
        succ = [it["success"] for it in its]
        mats = {k: [[its[k_ + 1][k]] if k_ + 1 < len(its) else [None] for k_ in range(int(cg.iterations))]
                for k in OUTCOMES}
        gates = {name: [{"after_task": it["iteration"] - 1, "weights": it["gate_weights"],
                         "entropy": it["gate_entropy"]} for it in its[1:] if "gate_weights" in it]}
        return Results(
            complete=complete, method=cfg.method.name, label=str(cfg.get("label") or cfg.method.name),
            policy=cfg.policy.name, seed=int(cfg.seed), backend=self.backend, tasks=self.tasks,
            task_order=cfg.tasks.get("name", "custom"), experiment=cfg.get("experiment_name", "default"),
            protocol=protocol_name(cfg, None),
            eval_scenarios=[name], eval_episodes=int(cg.eval_episodes), matrices=mats,
            initial={"success": succ[:1]} if succ else None, metrics={}, gates=gates if gates[name] else {},
            task_stats=[it["train_stats"] for it in its[1:] if it.get("train_stats")], iterations=its,
            stream={"results": str(self.out / "stream" / RESULTS_FILE), "tasks": self.stream_tasks,
                    "final_success": (self.stream.get("matrices") or {}).get("success", [[]])[-1]},
            identity=self.identity, labeler_eval=self.labeler_eval)


def run_stream(cfg: DictConfig, out: Path, run_dir: Path) -> dict:
    """Step 1: the scenario-adaptation stream in ``<out>/stream`` (:func:`mope.continual.run_continual`
    resumes it, or returns at once when it is done).

    Returns:
        The stream's results record.
    """
    stream_cfg = cfg.copy()
    OmegaConf.update(stream_cfg, "continual.out_dir", str(out / "stream"))
    OmegaConf.update(stream_cfg, "experiment_name", f"{cfg.get('experiment_name', 'default')}_stream")
    return run_continual(stream_cfg, run_dir)


def prepare(cfg: DictConfig, run_dir: Path) -> CaseRun:
    """The run folder and its identity check, the stream, the labeler and the learner at the first
    unfinished iteration (from the stream's last checkpoint, or from ``iter_<start-1>.pt``).

    The checkpoint holds the results record of its iteration, so a kill between it and results.json
    (or a missing results.json) loses nothing.

    Args:
        cfg: a config :func:`check_config` accepted.
        run_dir: the Hydra run folder.

    Raises:
        ConfigError: when the folder was written by a run with another config.
        CheckpointError: when a checkpoint or aggregated dataset to resume from is unreadable.
    """
    N = int(cfg.case_generalization.iterations)
    out = output_dir(cfg, run_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpts = Checkpoints(out / CHECKPOINTS_DIR, "iter")
    ckpts.folder.mkdir(exist_ok=True)
    spec = scenario_from_config(cfg, cfg.case_generalization.scenario)
    env_cfg = to_container(cfg.env)
    backend = env_cfg.pop("backend")
    identity = case_identity(cfg, spec)
    check_same_run(out, identity)

    stream = run_stream(cfg, out, run_dir)
    stream_tasks = list(cfg.tasks.order)
    datasets = make_datasets(cfg, stream_tasks)
    labeler = make_labeler(cfg)
    method, replay = make_method(cfg), make_replay(cfg)
    start = ckpts.last_finished(N + 1) + 1
    if start == 0:
        path = out / "stream" / CHECKPOINTS_DIR / f"task_{len(stream_tasks) - 1}.pt"
        state = load_checkpoint(path)
        iterations: list[dict] = []
    else:
        path = ckpts.path(start - 1)
        state = ckpts.load(start - 1, identity)
        iterations = Results.from_json(state["results"], f"checkpoint {path}").iterations[:start]
        print(f"resuming {out} at iteration {start}")
    policy = restore_policy(cfg, state["policy"], path)
    method.load_state_dict(state["method"])
    run = CaseRun(cfg=cfg, out=out, checkpoints=ckpts, spec=spec, backend=backend, env_cfg=env_cfg, identity=identity,
                  stream_tasks=stream_tasks, stream=stream, tasks=[f"{spec.name}_{k}" for k in range(1, N + 1)],
                  data_dir=out / "datasets", labeler=labeler, start=start, policy=policy, method=method, replay=replay,
                  grown=list(state["policy"]["grown"]), obs_dim=state["policy"]["obs_dim"],
                  action_dim=state["policy"]["action_dim"], iterations=iterations)
    finished = list(enumerate(datasets))
    for row in iterations:
        if row.get("trained"):
            w = load_aggregated(run.data_dir / f"W_{row['iteration']}.pt")
            finished.append((len(stream_tasks) + row["iteration"] - 1, training_set(run, row["iteration"], w)))
    restore_data_state(method, replay, finished, state.get("replay"))
    return run


def improve(run: CaseRun, runner: EpisodeRunner, k: int) -> dict:
    """Steps 2–4 for iteration ``k`` ≥ 1: π_{k-1}'s failure cases on train seeds → W_k → π_k.

    Probes π_{k-1} on :func:`probe_seeds`, lets the labeler drive the failure seeds, aggregates W_k
    (saved as ``datasets/W_<k>.pt``) and, when it has rows, learns it as task ``T + k - 1``.

    Returns:
        The iteration row's data entries (probe seeds and success, failure cases, W_k's size and
        sources, the labeler's success, ``train_stats`` when it trained).
    """
    cfg, cg, spec, c = run.cfg, run.cfg.case_generalization, run.spec, run.cfg.continual
    T = len(run.stream_tasks)
    seeds = probe_seeds(spec, int(cg.probe_episodes), int(cfg.seed), k)
    # The scripted labeler labels online: its action in every state, computed in the simulator.
    privileged = getattr(run.labeler, "privileged", None)
    run.method.begin_eval(run.policy)
    run.policy.eval()
    with seeded(cfg.seed, "eval", "probe", k):
        probes = runner.run(PolicyActor(run.policy, run.method), [(spec, s) for s in seeds], record_observations=True,
                            split="train", progress=c.progress, desc=f"probe {spec.name} {k}", privileged_label=privileged)
    run.policy.train()
    failures = [r for r in probes if is_failure(r)]
    driven = runner.run(run.labeler, [(spec, r.scenario_seed) for r in failures], record_observations=True,
                        split="train", progress=c.progress, desc=f"labeler {spec.name} {k}", privileged_label=privileged)
    w = aggregate(failures, driven, run.labeler, cg.failure_window, cg.get("labeler_min_speed"))
    data_info = {"trained": len(w) > 0, "probe_seeds": seeds, "probe_success": float(np.mean([r.success for r in probes])),
                 "failure_cases": len(failures),
                 "failure_seeds": [r.scenario_seed for r in failures],
                 "failures": [dict(seed=r.scenario_seed, length=r.length, crash=r.crash,
                                   out_of_road=r.out_of_road, timeout=r.timeout) for r in failures],
                 "dataset_size": len(w), "policy_states": int((w["source"] == POLICY_STATE).sum()) if len(w) else 0,
                 "labeler_states": int((w["source"] == LABELER_STATE).sum()) if len(w) else 0,
                 "labeler_success": float(np.mean([r.success for r in driven])) if driven else None}
    if len(w):
        save_aggregated(run.data_dir / f"W_{k}.pt", w)
        data = training_set(run, k, w)
        data_info["training_rows"] = len(data)
        run.policy, stats = learn_task(cfg, T + k - 1, data, run.policy, run.method, run.replay)
        run.grown.append(T + k - 1)
        data_info["train_stats"] = {"task": run.tasks[k - 1], **{s: float(v) for s, v in stats.items()}}
    return data_info


def label_errors(policy, method, data_dir: Path, k: int) -> dict[str, float]:
    """π_k's error on every aggregated dataset learnt so far: per ``W_j`` (j ≤ k, in ``data_dir``), the mean over its
    rows of ‖π_k's test-time action − the labeler's label‖². ``W_k``'s entry is the fit of the data just learnt, the
    earlier ones what is left of theirs (forgetting across iterations, the analogue of the success matrix's columns)."""
    out = {}
    method.begin_eval(policy)
    policy.eval()
    with torch.no_grad():
        for j in range(1, k + 1):
            path = data_dir / f"W_{j}.pt"
            if not path.is_file():  # an iteration without failure cases learnt nothing
                continue
            w = load_aggregated(path)
            err = 0.0
            for i in range(0, len(w), 4096):
                part = w[i:i + 4096]
                act = method.act(policy, TensorDict({"observation": part["observation"]}, batch_size=[len(part)]))
                err += float(((act["action"] - part["action"]) ** 2).sum())
            out[f"W_{j}"] = err / max(1, len(w))
    policy.train()
    return out


def add_label_errors(run: CaseRun) -> None:
    """Fills ``label_error`` into the iteration rows that lack it (records written before session 46), from each
    iteration's checkpoint and the datasets; a no-op for rows that have it."""
    for it in run.iterations[1:]:
        if "label_error" in it or not run.checkpoints.path(it["iteration"]).is_file():
            continue
        state = run.checkpoints.load(it["iteration"], run.identity)
        method = make_method(run.cfg)
        method.load_state_dict(state["method"])
        policy = restore_policy(run.cfg, state["policy"], run.checkpoints.path(it["iteration"]))
        it["label_error"] = label_errors(policy, method, run.data_dir, it["iteration"])


def evaluate_iteration(run: CaseRun, runner: EpisodeRunner, k: int, data_info: dict | None) -> dict:
    """π_k on the case scenario's held-out seeds: ``episodes_iter_<k>.json`` and the iteration's row.

    Returns:
        The row appended to ``run.iterations``.
    """
    cfg, spec = run.cfg, run.spec
    with seeded(cfg.seed, "eval", "case", k):
        ev = evaluate(run.policy, run.method, runner, [spec], int(cfg.case_generalization.eval_episodes),
                      progress=cfg.continual.progress)[spec.name]
    atomic_write_text(run.out / f"episodes_iter_{k}.json", json.dumps(ev["episodes_detail"]))
    row = {"iteration": k, **{key: ev[key] for key in OUTCOMES}, "episodes": ev["episodes"],
           **episode_cost({spec.name: ev}, [spec.name], "eval")}
    if "gate_weights" in ev:
        row["gate_weights"], row["gate_entropy"] = ev["gate_weights"], ev["gate_entropy"]
        row["gate_argmax_share"] = ev.get("gate_argmax_share")
    row.update(data_info or {"trained": False, "failure_cases": None, "dataset_size": None})
    if k > 0:
        row["label_error"] = label_errors(run.policy, run.method, run.data_dir, k)
    run.iterations.append(row)
    return row


#: The labeler's own episodes on the held-out seeds (:func:`evaluate_labeler`), in the run folder.
LABELER_EVAL_FILE = "labeler_eval.json"


def evaluate_labeler(run: CaseRun, runner: EpisodeRunner) -> dict[str, Any] | None:
    """The labeler itself on the iterations' held-out episodes: the same runner, seeds and simulator settings as
    :func:`evaluate_iteration` (the scripted labeler with its privileged labels), so Fig. 4 can set every iteration
    against the driver its data came from.

    Measured once per run folder: ``labeler_eval.json`` holds the summary and the per-episode outcomes, and a
    rerun reads it back (the folder's identity pins the labeler and the episodes), also with
    ``case_generalization.eval_labeler=false``, which only skips measuring it (``None`` where it was never measured).
    """
    cfg, spec = run.cfg, run.spec
    path = run.out / LABELER_EVAL_FILE
    if path.is_file():
        try:
            return dict(json.loads(path.read_text())["summary"])
        except (ValueError, KeyError, TypeError) as exc:
            raise CheckpointError(f"{path} is not a labeler evaluation ({exc!r}); delete it: rerunning measures it "
                                  "again") from exc
    if not cfg.case_generalization.get("eval_labeler", True):
        return None
    n = int(cfg.case_generalization.eval_episodes)
    with measured("labeler_eval") as cost, seeded(cfg.seed, "eval", "labeler"):
        results = runner.run(run.labeler, eval_jobs([spec], n), split="eval", progress=cfg.continual.progress,
                             desc=f"labeler eval {spec.name}", privileged_label=getattr(run.labeler, "privileged", None))
    rates = summarize(results)[spec.name]
    summary = {**{key: rates[key] for key in OUTCOMES}, "episodes": len(results),
               "env_steps": int(sum(r.length for r in results)), "wall_seconds": cost["labeler_eval_wall_seconds"],
               "cpu_seconds": cost["labeler_eval_cpu_seconds"]}
    atomic_write_text(path, json.dumps({"summary": summary, "episodes_detail": episode_details(results)}))
    return summary


def write_iteration(run: CaseRun, k: int) -> None:
    """Checkpoint ``iter_<k>.pt``, then ``results.json``.

    Checkpoint first, then results: an iterations entry always has its checkpoint, and the checkpoint
    holds the same record.
    """
    record = run.results(complete=False).to_json()
    run.checkpoints.save(k, iteration=k, identity=json.dumps(run.identity),
                         policy=policy_state(run.policy, run.grown, run.obs_dim, run.action_dim),
                         method=run.method.state_dict(), replay=replay_state(run.replay), results=record)
    atomic_write_text(run.out / RESULTS_FILE, record)


def finish(run: CaseRun) -> dict:
    """The complete record (iteration rows without ``label_error`` get it from their checkpoints), with the Fig. 7
    renders when ``case_generalization.renders`` > 0.

    Returns:
        The record (:meth:`Results.to_dict`), as ``results.json`` holds it.
    """
    cfg, cg, its = run.cfg, run.cfg.case_generalization, run.iterations
    add_label_errors(run)
    final = run.results(complete=True)
    if int(cg.renders) > 0 and int(cg.iterations) > 0 and its[1].get("failures"):
        first = run.checkpoints.load(0, run.identity)
        before_method = make_method(cfg)
        before_method.load_state_dict(first["method"])
        before = restore_policy(cfg, first["policy"], run.checkpoints.path(0))
        final.renders = write_renders(run.out, its[1]["failures"][: int(cg.renders)], before, run.policy,
                                      before_method, run.method, run.spec, run.backend, run.env_cfg)
    atomic_write_text(run.out / RESULTS_FILE, final.to_json())
    print(f"\n{cfg.method.name} on {run.backend}, seed {cfg.seed}: {run.spec.name} success per iteration "
          + ", ".join(f"{it['iteration']}: {it['success']:.2f}" for it in its))
    print(f"results: {run.out / RESULTS_FILE}")
    return final.to_dict()


def run_case_generalization(cfg: DictConfig, run_dir: Path) -> dict:
    """Runs the stream, then the urban iterations k = 0 … N for ``cfg.method`` (resuming where it stopped).

    Args:
        cfg: the composed config (``+experiment=case_generalization``).
        run_dir: the Hydra run folder.

    Returns:
        What ``results.json`` holds (:class:`mope.results.Results` as a dict).
    """
    check_config(cfg)
    run = prepare(cfg, run_dir)
    cg = cfg.case_generalization
    with EpisodeRunner(run.backend, run.env_cfg, int(cg.num_workers)) as runner:
        for k in range(run.start, int(cg.iterations) + 1):
            with measured("improve") as improve_cost:  # probe, labeler episodes, W_k, training
                data_info = improve(run, runner, k) if k > 0 else None
            with measured("eval") as eval_cost:
                row = evaluate_iteration(run, runner, k, data_info)
            row.update(eval_cost, **(improve_cost if k > 0 else {}))
            write_iteration(run, k)
            print(f"iteration {k}: {run.spec.name} success {row['success']:.2f} over {row['episodes']} held-out episodes"
                  + ("" if data_info is None else f"; trained on {data_info['dataset_size']} states from "
                     f"{data_info['failure_cases']}/{cg.probe_episodes} failure cases"))
        run.labeler_eval = evaluate_labeler(run, runner)
    if run.labeler_eval is not None:
        print(f"the labeler on the same {run.labeler_eval['episodes']} held-out episodes: {run.spec.name} success "
              f"{run.labeler_eval['success']:.2f}")
    return finish(run)
