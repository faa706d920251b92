"""Env construction: gymnasium envs per backend, and the picklable TorchRL env factory."""

from __future__ import annotations

import multiprocessing as mp
from dataclasses import dataclass, field
from typing import Any, Mapping

import gymnasium as gym

from mope.config import check_choice, to_container
from mope.envs.layout import FLOAT_KEYS, OUTCOME_KEYS
from mope.envs.scenarios import BACKENDS, ScenarioSpec, load_scenario


def make_gym_env(
    scenario: str | ScenarioSpec | Mapping[str, Any],
    backend: str = "metadrive",
    split: str = "train",
    env_cfg: Mapping[str, Any] | None = None,
    render_mode: str | None = None,
    **overrides: Any,
) -> gym.Env:
    """Builds a scenario as a gymnasium env on one backend.

    Args:
        scenario: a shipped scenario name (``conf/scenarios/<name>.yaml``), a spec, or a
            ``{"name": ..., **fields}`` mapping.
        backend: ``metadrive``, ``highway`` or ``toy`` (the 1-D test task; the scenario is ignored).
        split: ``train`` or ``eval`` (which seed range episodes use).
        env_cfg: backend options (``conf/env/<backend>.yaml`` minus ``backend``).
        render_mode: passed to the backend (``topdown`` / ``rgb_array``).
        **overrides: scenario fields to replace when ``scenario`` is a name, e.g. ``traffic_density=0``.
    """
    check_choice(backend, (*BACKENDS, "toy"), "env.backend")
    if backend == "toy":  # one task whatever the scenario (conf/env/toy.yaml)
        from mope.envs.toy import ToyGymEnv, ToyParams

        return ToyGymEnv(ToyParams(**{k: v for k, v in dict(env_cfg or {}).items() if k != "backend"}), split=split)
    if isinstance(scenario, str):
        spec = load_scenario(scenario, overrides)
    elif isinstance(scenario, ScenarioSpec):
        spec = scenario
    else:
        raw = dict(scenario)
        spec = ScenarioSpec.from_config(raw.pop("name"), raw)
    env_cfg = {k: v for k, v in dict(env_cfg or {}).items() if k != "backend"}
    if backend == "metadrive":
        from mope.envs.metadrive_backend import MetaDriveDrivingEnv

        return MetaDriveDrivingEnv(spec, split=split, env_cfg=env_cfg, render_mode=render_mode)
    from mope.envs.highway_backend import HighwayDrivingEnv

    return HighwayDrivingEnv(spec, split=split, env_cfg=env_cfg, render_mode=render_mode)


def register_envs() -> None:
    """Registers ``mope/<scenario>-v0`` gymnasium ids for the shipped scenarios.

    ``gymnasium.make("mope/intersection-v0", backend="metadrive")``; every keyword of
    :func:`make_gym_env` passes through.
    """
    for name in ("intersection", "circular", "roundabout", "urban"):
        env_id = f"mope/{name}-v0"
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="mope.envs.factory:make_gym_env", kwargs={"scenario": name},
                         disable_env_checker=True)


@dataclass
class EnvFactory:
    """A picklable zero-argument callable that builds one TorchRL env (for worker processes).

    Holds only plain data, so it crosses the ``spawn`` boundary of TorchRL collectors.

    Attributes:
        scenario: the spec as a plain dict (``ScenarioSpec.to_dict()``).
        backend: ``metadrive`` or ``highway``.
        split: ``train`` or ``eval``.
        env_cfg: backend options.
        seed: seeds the episode sampler of the env (None: unseeded).
        device: TorchRL device of the env's outputs.
    """

    scenario: dict
    backend: str
    split: str = "train"
    env_cfg: dict = field(default_factory=dict)
    seed: int | None = None
    device: str = "cpu"

    def __call__(self):
        return make_torchrl_env(
            ScenarioSpec.from_config(self.scenario["name"], {k: v for k, v in self.scenario.items() if k != "name"}),
            backend=self.backend, split=self.split, env_cfg=self.env_cfg, seed=self.seed, device=self.device,
        )


def make_env_factory(cfg: Any, scenario: str | None = None, split: str = "train", seed: int | None = None):
    """A picklable zero-argument env factory from a composed top-level config (``cfg.env``,
    ``cfg.scenarios``): an :class:`EnvFactory` for the driving backends, a
    :class:`~mope.envs.toy.ToyEnvFactory` for ``env=toy`` (the scenario is ignored there)."""
    from mope.envs.scenarios import scenario_from_config

    env_cfg = to_container(cfg.env)
    backend = check_choice(env_cfg.get("backend"), (*BACKENDS, "toy"), "env.backend")
    options = {k: v for k, v in env_cfg.items() if k != "backend"}
    if backend == "toy":
        from mope.envs.toy import ToyEnvFactory

        return ToyEnvFactory(params=options, split=split, seed=seed)
    spec = scenario_from_config(cfg, scenario)
    return EnvFactory(scenario=spec.to_dict(), backend=backend, split=split, env_cfg=options, seed=seed)


def ensure_standard_start_method() -> None:
    """Makes the process-wide start method one that child processes know.

    A spawned child re-applies its parent's global start method. Inside a joblib (loky) worker,
    which Hydra's joblib launcher runs sweep jobs in, that method is ``loky``: a plain
    ``multiprocessing`` child cannot set it and dies at start-up ("cannot find context for
    'loky'"). This sets ``spawn`` there and leaves a standard method alone.
    """
    current = mp.get_start_method(allow_none=True)
    if current is not None and current not in mp.get_all_start_methods():
        mp.set_start_method("spawn", force=True)


def episode_cap(cfg: Any, scenario: str | None = None) -> int:
    """The longest possible episode (env steps) of the configured task: the scenario's horizon
    (``env.horizon`` on the toy env)."""
    if cfg.env.backend == "toy":
        return int(cfg.env.horizon)
    from mope.envs.scenarios import scenario_from_config

    return scenario_from_config(cfg, scenario).horizon


def make_isolated_env(cfg: Any, split: str, seed: int, scenario: str | None = None):
    """An env for evaluation or data collection. MetaDrive allows one engine per process, so a
    MetaDrive env runs in a worker process (a one-env ``ParallelEnv``); the others in process."""
    factory = make_env_factory(cfg, scenario, split=split, seed=seed)
    if cfg.env.backend == "metadrive":
        from torchrl.envs import ParallelEnv

        ensure_standard_start_method()
        return ParallelEnv(1, factory, mp_start_method="spawn")
    return factory()


def task_identity(cfg: Any, scenario: str | None = None) -> dict:
    """What defines the task of an expert or a dataset: the env options and (on the driving
    backends) the scenario spec."""
    if cfg.env.backend == "toy":
        return to_container(cfg.env)
    return {"env": to_container(cfg.env), "scenario": to_container(cfg.scenarios[scenario or cfg.scenario])}


def make_torchrl_env(
    spec: ScenarioSpec,
    backend: str = "metadrive",
    split: str = "train",
    env_cfg: Mapping[str, Any] | None = None,
    seed: int | None = None,
    device: str = "cpu",
):
    """A TorchRL ``TransformedEnv`` for a scenario.

    Output keys: ``observation`` (259 float32), ``action`` (2), ``reward``, ``done`` /
    ``terminated`` / ``truncated``, the info keys of :mod:`mope.envs.layout` (``success``, ``crash``,
    ``out_of_road``, ``timeout`` as bool, ``route_completion`` and the reward terms as float32),
    ``step_count`` and ``episode_reward``.
    """
    import torch
    from torchrl.data import Bounded, Composite, Unbounded
    from torchrl.envs import Compose, GymWrapper, RewardSum, StepCounter, TransformedEnv
    from torchrl.envs.libs.gym import set_gym_backend
    from torchrl.envs.gym_like import default_info_dict_reader

    gym_env = make_gym_env(spec, backend=backend, split=split, env_cfg=env_cfg)
    with set_gym_backend("gymnasium"):
        base = GymWrapper(gym_env, device=device)
    info_spec = Composite(
        {k: Bounded(0, 1, shape=(), dtype=torch.bool, device=device) for k in OUTCOME_KEYS}
        | {k: Unbounded(shape=(), dtype=torch.float32, device=device) for k in FLOAT_KEYS}
    )
    base.set_info_dict_reader(default_info_dict_reader(list(OUTCOME_KEYS + FLOAT_KEYS), spec=info_spec))
    env = TransformedEnv(base, Compose(StepCounter(), RewardSum()))
    if seed is not None:
        env.set_seed(seed)
    return env
