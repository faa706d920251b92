"""Expert datasets: an expert's rollouts on one scenario, as a TensorDict memmap on disk.

``python train.py stage=collect scenario=<name>`` (or :func:`dataset_for` from another stage)
rolls out the scenario's expert on its *train* seeds (disjoint from the evaluation seeds) and
writes ``<dataset.root>/<backend>/<scenario>/<key>/``:

- ``data/``: a TensorDict memmap with one row per transition:
  ``observation`` ``[N, obs_dim]``; ``action`` ``[N, A]`` (the expert's deterministic action, the
  behaviour-cloning label); ``action_loc`` / ``action_scale`` ``[N, A]`` (the expert's
  pre-tanh Gaussian); ``reward`` / ``done`` ``[N, 1]``; ``success`` ``[N]`` (whether the
  transition's episode reached the destination); ``episode`` ``[N]`` (episode index in the
  dataset); ``scenario`` ``[N]`` (the scenario's index in ``meta.json["scenarios"]``).
- ``meta.json``: config, the expert's sha256, sizes, and the success rate of all collecting episodes.

``<key>`` hashes the dataset config, the scenario, the env and the expert's sha256: an unchanged
config reuses the dataset, a changed one collects a new one. The folder is written as a temporary
sibling and renamed into place.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from mope.config import protocol_name, require, to_container
from mope.errors import DatasetError
from mope.experts.checkpoint import config_hash, eval_file_name, file_sha256, load_policy, load_policy_info
from mope.experts.sac import ExpertPolicy  # noqa: F401 (its former home: tests and callers import it here)

FORMAT = "mope-expert-dataset-v1"
#: Per-transition keys and their trailing shapes (``obs`` / ``act`` stand for the dims in meta.json).
KEYS = {
    "observation": ("obs",), "action": ("act",), "action_loc": ("act",), "action_scale": ("act",),
    "reward": (1,), "done": (1,), "success": (), "episode": (), "scenario": (),
}


# ------------------------------------------------------------------------------------- config
def for_scenario(cfg: DictConfig, scenario: str | None) -> DictConfig:
    """A copy of ``cfg`` whose ``scenario`` is ``scenario`` (so ``${scenario}`` paths follow it)."""
    if scenario is None or scenario == cfg.scenario:
        return cfg
    out = cfg.copy()
    OmegaConf.update(out, "scenario", scenario)
    return out


def check_dataset_config(ds: Any) -> None:
    """Validates the ``dataset`` node; raises :class:`~mope.config.ConfigError` naming the key."""
    for key in ("transitions", "max_episodes"):
        v = ds.get(key)
        require(isinstance(v, int) and not isinstance(v, bool) and v > 0, f"dataset.{key}",
                f"got {v!r}; it must be an integer > 0")
    require(isinstance(ds.noise_std, (int, float)) and ds.noise_std >= 0, "dataset.noise_std",
            f"got {ds.noise_std!r}; it must be a number >= 0")
    require(isinstance(ds.only_success, bool), "dataset.only_success", f"got {ds.only_success!r}; use true or false")


def _identity(cfg: DictConfig, expert_sha: str) -> dict:
    """What determines a dataset (its folder key): collection options, task, expert and seed."""
    from mope.envs.factory import task_identity

    ds = {k: v for k, v in to_container(cfg.dataset).items() if k not in ("root", "expert", "progress_bar")}
    return {"dataset": ds, "scenario": cfg.scenario, "task": task_identity(cfg), "expert_sha256": expert_sha,
            "seed": int(cfg.dataset.seed)}


#: The experts this repository ships: ``experts/<backend>/<scenario>/policy.pt`` (see experts/README.md).
SHIPPED_EXPERTS = Path(__file__).resolve().parents[2] / "experts"
EXPERT_CHOICES = ("auto", "shipped", "trained")


def shipped_expert(backend: str, scenario: str) -> Path:
    """The path of the expert the repository ships for ``backend`` / ``scenario`` (it may not exist)."""
    return SHIPPED_EXPERTS / str(backend) / str(scenario) / "policy.pt"


def expert_policy_path(cfg: DictConfig, scenario: str | None = None) -> Path:
    """The expert policy a dataset of ``scenario`` is rolled out with, from ``dataset.expert``:

    - ``auto`` (default): the shipped expert ``experts/<backend>/<scenario>/policy.pt`` where the
      repository has one, else the one trained here (``${expert.out_dir}/policy.pt``);
    - ``shipped`` / ``trained``: only that one;
    - anything else: a path to a ``policy.pt`` (``${scenario}`` in it follows the scenario).

    Raises:
        FileNotFoundError: naming ``dataset.expert`` and the command that trains the missing expert.
    """
    cfg = for_scenario(cfg, scenario)
    choice = str(cfg.dataset.expert)
    shipped = shipped_expert(cfg.env.backend, cfg.scenario)
    trained = Path(str(cfg.expert.out_dir)) / "policy.pt"
    if choice == "auto":
        candidates = [shipped, trained]
    elif choice == "shipped":
        candidates = [shipped]
    elif choice == "trained":
        candidates = [trained]
    else:
        candidates = [Path(choice)]
    for path in candidates:
        if path.is_file():
            return path
    tried = " nor ".join(str(p) for p in candidates)
    raise FileNotFoundError(
        f"config key `dataset.expert` ({choice}): no expert policy for {cfg.env.backend}/{cfg.scenario}: "
        f"{tried} does not exist; train one with `python train.py stage=expert scenario={cfg.scenario} "
        f"env={cfg.env.backend}`, or set dataset.expert to one of {', '.join(EXPERT_CHOICES)} or a policy.pt path")


def env_sizes(cfg: DictConfig) -> tuple[int, int]:
    """``(obs_dim, action_dim)`` of ``cfg.env``'s observations and actions (no simulator started)."""
    if cfg.env.backend == "toy":
        return int(cfg.env.obs_dim), 1
    from mope.envs.layout import ACTION_DIM, OBS_DIM

    return OBS_DIM, ACTION_DIM


def check_expert_for(cfg: DictConfig, scenario: str | None = None) -> Path | None:
    """Start-up check of the expert a missing dataset of ``scenario`` would be collected with: it
    exists, is a policy file, and reads this env's observations and writes its actions.

    Returns:
        The expert's path (``None`` when the dataset is already there: nothing will be collected).

    Raises:
        FileNotFoundError: naming ``dataset.expert`` when there is no such expert.
        ConfigError: naming ``dataset.expert`` and the file when its sizes do not fit the env.
    """
    from mope.errors import ConfigError

    cfg = for_scenario(cfg, scenario)
    if dataset_path(cfg).is_dir():
        return None
    path = expert_policy_path(cfg)
    info = load_policy_info(path)
    obs_dim, action_dim = env_sizes(cfg)
    if (info["obs_dim"], info["action_dim"]) != (obs_dim, action_dim):
        raise ConfigError(f"config key `dataset.expert`: {path} reads {info['obs_dim']}-dim observations and writes "
                          f"{info['action_dim']}-dim actions, but env={cfg.env.backend} has {obs_dim} and {action_dim}; "
                          f"give an expert trained on env={cfg.env.backend}")
    return path


def dataset_path(cfg: DictConfig, scenario: str | None = None) -> Path:
    """Where the dataset of this config and expert lives (whether or not it exists yet)."""
    cfg = for_scenario(cfg, scenario)
    return _dataset_dir(cfg, file_sha256(expert_policy_path(cfg)))


def _dataset_dir(cfg: DictConfig, expert_sha: str) -> Path:
    """The dataset folder of a per-scenario ``cfg`` whose expert file has the sha256 ``expert_sha``."""
    key = config_hash(_identity(cfg, expert_sha))[:16]
    return Path(cfg.dataset.root) / str(cfg.env.backend) / str(cfg.scenario) / key


def expert_record(cfg: DictConfig, scenario: str | None = None) -> dict:
    """Which expert ``scenario``'s dataset comes from under this config: the dataset ``key``, the
    expert file's ``sha256`` and, where the quote beside the expert for this config's protocol
    (``eval.json``, or ``eval-<protocol>.json``: :func:`~mope.experts.checkpoint.eval_file_name`)
    quotes that very file, its ``success``, ``episodes`` and ``eval_seeds`` (else ``None``): what a
    cloned policy's success is to be set against. No simulator starts and nothing is collected."""
    cfg = for_scenario(cfg, scenario)
    expert = expert_policy_path(cfg)
    sha = file_sha256(expert)
    record = {"key": _dataset_dir(cfg, sha).name, "expert_sha256": sha, "success": None, "episodes": None,
              "eval_seeds": None}
    try:
        ev = json.loads((expert.parent / eval_file_name(protocol_name(cfg))).read_text())
    except (OSError, ValueError):
        return record
    if ev.get("policy_sha256") == sha:
        record.update(success=ev.get("success"), episodes=ev.get("episodes"), eval_seeds=ev.get("eval_seeds"),
                      protocol=ev.get("protocol", "heldout"))
    return record


# -------------------------------------------------------------------------------------- collect
@torch.no_grad()
def collect(cfg: DictConfig, out_dir: Path) -> dict:
    """Rolls out ``cfg.dataset.expert`` on ``cfg.scenario`` and writes the dataset to ``out_dir``.

    Returns:
        The dataset's ``meta.json`` content.
    """
    from mope.seeding import seeded

    ds = cfg.dataset
    check_dataset_config(ds)
    expert_path = check_expert_for(cfg) or expert_policy_path(cfg)
    # Collection draws (the expert's noise, loading it) from its own seed, never from the run's RNG.
    with seeded(int(ds.seed), "collect", cfg.env.backend, cfg.scenario):
        return _collect(cfg, out_dir, expert_path)


def _collect(cfg: DictConfig, out_dir: Path, expert_path: Path) -> dict:
    import sys

    from tqdm.auto import tqdm

    from mope.envs.factory import episode_cap, make_isolated_env

    ds = cfg.dataset
    expert_sha = file_sha256(expert_path)
    actor, info = load_policy(expert_path)
    policy = TensorDictModule(ExpertPolicy(actor, ds.noise_std), in_keys=["observation"],
                              out_keys=["action", "expert_action", "action_loc", "action_scale"])
    scenarios = list(cfg.scenarios.keys())
    scenario_index = scenarios.index(cfg.scenario) if cfg.scenario in scenarios else -1
    env = make_isolated_env(cfg, split="train", seed=int(cfg.dataset.seed))
    cap = episode_cap(cfg)
    target = int(ds.transitions)
    parts, kept, successes, episodes = [], 0, 0, 0
    noise = f" (executed with noise std {ds.noise_std})" if ds.noise_std else ""
    print(f"collecting {cfg.scenario} on {cfg.env.backend}: {target:,} transitions from {expert_path}{noise}", flush=True)
    bar = tqdm(total=target, desc=f"collect {cfg.scenario}", unit="transition", dynamic_ncols=True,
               disable=not ds.get("progress_bar", True),
               mininterval=0.1 if sys.stderr.isatty() else 30.0)  # a log file gets a line every 30 s
    try:
        env.set_seed(int(cfg.dataset.seed))
        while kept < target and episodes < int(ds.max_episodes):
            td = env.rollout(max_steps=cap, policy=policy, break_when_any_done=True).reshape(-1)
            episodes += 1
            success = bool(td[-1].get(("next", "success")))
            successes += int(success)
            bar.set_postfix(episodes=episodes, success=round(successes / episodes, 3), refresh=False)
            if ds.only_success and not success:
                continue
            n = td.numel()
            parts.append(TensorDict(
                observation=td.get("observation"), action=td.get("expert_action"),
                action_loc=td.get("action_loc"), action_scale=td.get("action_scale"),
                reward=td.get(("next", "reward")), done=td.get(("next", "done")),
                success=torch.full((n,), success), episode=torch.full((n,), len(parts), dtype=torch.int64),
                scenario=torch.full((n,), scenario_index, dtype=torch.int64), batch_size=[n]))
            kept += n
            bar.update(min(n, target - bar.n))
    finally:
        bar.close()
        env.close()
    if not parts:
        raise DatasetError(
            f"the expert {expert_path} succeeded in none of {episodes} episodes on {cfg.scenario}, so no episode "
            "was kept; train the expert further or set dataset.only_success=false")
    data = torch.cat(parts)[:target]
    meta = {
        "scenario": cfg.scenario, "scenario_index": scenario_index, "scenarios": scenarios,
        "backend": str(cfg.env.backend),
        "config": _identity(cfg, expert_sha),
        "expert": {"path": str(expert_path), "sha256": expert_sha, "frames": info.get("frames"), "eval": info.get("eval")},
        "episodes_collected": episodes,
        "success_rate": successes / episodes,
    }
    return write_dataset(data, meta, out_dir, episodes=len(parts))


def write_dataset(data: TensorDict, meta: dict, out_dir: Path, episodes: int | None = None) -> dict:
    """Writes ``data`` (the keys of :data:`KEYS`) and ``meta`` as a dataset folder, atomically.

    Args:
        data: a TensorDict ``[N]``.
        meta: extra ``meta.json`` fields (format, sizes and key shapes are added here).
        out_dir: the final folder; it is written as a temporary sibling and renamed into place
            (if another process published it first, theirs is kept).
        episodes: the number of episodes in ``data`` (default: distinct ``episode`` values).

    Returns:
        The full ``meta.json`` content.
    """
    out_dir = Path(out_dir)
    missing = [k for k in KEYS if k not in data.keys()]
    if missing:
        raise DatasetError(f"cannot write {out_dir}: keys {missing} are missing from the data")
    data = data.select(*KEYS)
    meta = {
        "format": FORMAT, **meta,
        "sizes": {"transitions": data.numel(),
                  "episodes": int(episodes if episodes is not None else data["episode"].unique().numel()),
                  "obs_dim": int(data["observation"].shape[-1]), "action_dim": int(data["action"].shape[-1])},
        "keys": {k: {"shape": list(data[k].shape), "dtype": str(data[k].dtype).removeprefix("torch.")} for k in KEYS},
    }
    tmp = out_dir.with_name(f"{out_dir.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    data.memmap(tmp / "data")
    (tmp / "meta.json").write_text(json.dumps(meta, indent=2))
    try:
        os.replace(tmp, out_dir)
    except OSError:  # another process published the same dataset first: keep theirs
        shutil.rmtree(tmp, ignore_errors=True)
    return meta


# ----------------------------------------------------------------------------------------- load
def _expected_bytes(shape: list[int], dtype: str) -> int:
    return math.prod(shape) * torch.empty((), dtype=getattr(torch, dtype)).element_size()


def load_dataset(path: str | Path, obs_dim: int | None = None, action_dim: int | None = None) -> TensorDict:
    """Opens a dataset written by :func:`collect` (memory-mapped, read-only use intended).

    Args:
        path: the dataset folder (holding ``meta.json`` and ``data/``).
        obs_dim, action_dim: sizes the caller needs; a dataset of other sizes is refused.

    Returns:
        A TensorDict ``[N]`` with the keys of :data:`KEYS`.

    Raises:
        DatasetError: naming the file and what is wrong (missing, truncated, wrong size, missing key).
    """
    path = Path(path)
    meta_path = path / "meta.json"
    if not meta_path.is_file():
        raise DatasetError(f"{meta_path} is missing: {path} is not a complete mope dataset "
                           "(delete the folder and collect it again with `python train.py stage=collect`)")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{meta_path} is not valid JSON ({exc}); delete {path} and collect it again") from exc
    if meta.get("format") != FORMAT:
        raise DatasetError(f"{meta_path}: format {meta.get('format')!r} is not {FORMAT!r}")
    sizes = meta["sizes"]
    dims = {"obs": sizes["obs_dim"], "act": sizes["action_dim"]}
    for name, want in (("obs_dim", obs_dim), ("action_dim", action_dim)):
        if want is not None and sizes[name] != want:
            raise DatasetError(f"{meta_path}: the dataset has {name}={sizes[name]} but {want} is needed "
                               f"(was it collected on another env or observation layout?)")
    data_dir = path / "data"
    for key, trailing in KEYS.items():
        shape = [sizes["transitions"], *(dims.get(d, d) for d in trailing)]
        declared = meta["keys"].get(key)
        if declared is None:
            raise DatasetError(f"{meta_path}: key {key!r} is missing from the dataset")
        if declared["shape"] != shape:
            raise DatasetError(f"{meta_path}: key {key!r} has shape {declared['shape']}, expected {shape} from its sizes")
        file = data_dir / f"{key}.memmap"
        if not file.is_file():
            raise DatasetError(f"{file} is missing: the dataset has no {key!r} data")
        want_bytes = _expected_bytes(shape, declared["dtype"])
        if file.stat().st_size != want_bytes:
            raise DatasetError(f"{file} is truncated or damaged: {file.stat().st_size} bytes, expected {want_bytes} "
                               f"for {key} {shape} {declared['dtype']}; delete {path} and collect it again")
    try:
        data = TensorDict.load_memmap(data_dir)
    except Exception as exc:  # noqa: BLE001 — any unreadable memmap gets the same clear message
        raise DatasetError(f"{data_dir} cannot be opened as a TensorDict memmap ({exc})") from exc
    for key in KEYS:
        if key not in data.keys():
            raise DatasetError(f"{data_dir}: key {key!r} is missing")
        if list(data[key].shape) != meta["keys"][key]["shape"]:
            raise DatasetError(f"{data_dir / (key + '.memmap')}: shape {list(data[key].shape)} does not match "
                               f"{meta_path} ({meta['keys'][key]['shape']})")
        check_finite(data[key], data_dir / f"{key}.memmap", path)
    return data


def check_finite(values: torch.Tensor, file: Path, folder: Path | None = None) -> None:
    """Refuses a floating-point tensor with a NaN or an infinity (one bad row would turn every
    trained parameter NaN); the error names the file, the first bad row and how many there are."""
    if not values.is_floating_point():
        return
    bad = ~torch.isfinite(values)
    if bad.any():
        rows = bad.reshape(len(values), -1).any(-1) if values.dim() else bad.reshape(1)
        first = int(rows.nonzero()[0, 0])
        raise DatasetError(f"{file} holds non-finite values (NaN or inf) in {int(rows.sum())} of {len(rows)} rows, "
                           f"the first at row {first}; delete {folder or file} and collect it again")


def load_meta(path: str | Path) -> dict:
    """A dataset's ``meta.json``."""
    return json.loads((Path(path) / "meta.json").read_text())


def dataset_for(cfg: DictConfig, scenario: str | None = None, verbose: bool = True) -> Path:
    """The dataset folder of ``scenario``'s expert under this config: reused if present, else collected.

    Args:
        cfg: the composed top-level config (``dataset``, ``env``, ``scenarios``, ``seed``).
        scenario: the scenario name (default: ``cfg.scenario``).
        verbose: print one line saying which dataset is used (collection always prints its own).

    Returns:
        The dataset folder, for :func:`load_dataset`.
    """
    cfg = for_scenario(cfg, scenario)
    check_dataset_config(cfg.dataset)
    path = dataset_path(cfg)
    if path.is_dir():
        data = load_dataset(path)  # refuses a damaged one with a clear message
        if verbose:
            print(f"dataset of {cfg.scenario}: {path} ({data.numel():,} transitions, collected before)", flush=True)
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    meta = collect(cfg, path)
    print(f"collected {cfg.scenario}: {meta['sizes']['transitions']:,} transitions in {meta['sizes']['episodes']} "
          f"episodes ({time.perf_counter() - t0:.0f} s; expert success {meta['success_rate']:.2f} over "
          f"{meta['episodes_collected']} episodes) -> {path}", flush=True)
    return path


def run_collect(cfg: DictConfig, run_dir: Path) -> dict:
    """``stage=collect``: collect (or reuse) the dataset of ``cfg.scenario``'s expert."""
    path = dataset_path(cfg)
    reused = path.is_dir()
    path = dataset_for(cfg, verbose=False)
    meta = load_meta(path)
    verb = "reused" if reused else "collected"
    print(f"{verb} {path}: {meta['sizes']['transitions']} transitions, {meta['sizes']['episodes']} episodes; "
          f"expert success while collecting {meta['success_rate']:.2f} over {meta['episodes_collected']} episodes")
    result = {"path": str(path), "reused": reused, **meta["sizes"], "success_rate": meta["success_rate"]}
    (Path(run_dir) / "dataset.json").write_text(json.dumps(result, indent=2))
    return result
