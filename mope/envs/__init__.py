"""Driving scenarios on MetaDrive and highway-env with one observation / action / info layout."""

from mope.envs.factory import EnvFactory, make_env_factory, make_gym_env, make_torchrl_env, register_envs
from mope.envs.layout import ACTION_DIM, EGO, INFO_KEYS, LIDAR, LIDAR_BEAMS, LIDAR_RANGE_M, NAV, OBS_DIM
from mope.envs.scenarios import BACKENDS, KINDS, ScenarioSpec, load_scenario, scenario_from_config

register_envs()

__all__ = [
    "ACTION_DIM", "BACKENDS", "EGO", "INFO_KEYS", "KINDS", "LIDAR", "LIDAR_BEAMS", "LIDAR_RANGE_M", "NAV",
    "OBS_DIM", "EnvFactory", "ScenarioSpec", "load_scenario", "make_env_factory", "make_gym_env",
    "make_torchrl_env", "register_envs", "scenario_from_config",
]
