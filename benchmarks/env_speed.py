"""Env steps/s per scenario × backend: mope's env against the raw simulator, in the same run.

    python benchmarks/env_speed.py                      # all scenarios, both backends
    python benchmarks/env_speed.py --backends metadrive --steps 3000 --repeats 3

Speeds are steps per CPU-second of the benchmark process (a shared machine's other load then
does not tilt the ratio). Each measurement drives the same seeded random actions (steering ±0.3, throttle in [0, 1]) for
``--steps`` steps, resets included, and alternates raw / ours ``--repeats`` times so that drift of a
shared machine hits both alike; the table shows medians and the ratio ours / raw.

Raw MetaDrive is ``MetaDriveEnv`` with the very config mope builds (map, traffic, horizon) and
MetaDrive's own reward; raw highway-env is its closest built-in env (``intersection-v1``,
``roundabout-v0``, ``racetrack-v0`` for the curve) with continuous actions and its default
observation, at the same simulation / policy frequency. mope's highway env builds its own roads and
computes the 259-dim observation, so that ratio compares two different simulations, not a wrapper.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

SCENARIOS = ("intersection", "circular", "roundabout", "urban")


def drive(env, steps: int, seed: int = 0) -> float:
    """Steps per CPU-second of ``env`` under seeded random actions; resets count in the time.

    CPU time of this process (``time.process_time``), not wall time: on a shared machine other
    processes' load then slows neither side of the ratio.
    """
    rng = np.random.default_rng(seed)
    actions = np.stack([rng.uniform(-0.3, 0.3, steps), rng.uniform(0.0, 1.0, steps)], 1).astype(np.float32)
    episode = 0
    env.reset(seed=seed)
    start = time.process_time()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            episode += 1
            env.reset(seed=seed + episode)
    return steps / (time.process_time() - start)


def raw_metadrive(spec):
    from metadrive.envs.metadrive_env import MetaDriveEnv

    from mope.envs.metadrive_backend import disable_asset_download, metadrive_config

    disable_asset_download()
    config = metadrive_config(spec, "train", {"log_level": "WARNING"})
    env = MetaDriveEnv(config)

    class Seeded:  # MetaDrive wants seeds in its range; mope's env maps any seed into it
        def reset(self, seed):
            return env.reset(seed=config["start_seed"] + seed % config["num_scenarios"])

        step = staticmethod(env.step)
        close = staticmethod(env.close)

    return Seeded()


class SameScenarios:
    """mope's env reset to scenario ``start + seed``, the scenarios the raw MetaDrive env runs."""

    def __init__(self, env, spec):
        self.env, self.seeds = env, spec.train_seeds

    def reset(self, seed):
        return self.env.reset(options={"scenario_seed": self.seeds.start + seed % self.seeds.num})

    def step(self, action):
        return self.env.step(action)

    def close(self):
        self.env.close()


def raw_highway(spec, env_cfg):
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the ids)

    env_id = {"intersection": "intersection-v1", "circular": "racetrack-v0", "roundabout": "roundabout-v0",
              "urban": "intersection-v1"}[spec.kind]
    config = {
        "action": {"type": "ContinuousAction", "longitudinal": True, "lateral": True},
        "simulation_frequency": env_cfg.get("simulation_frequency", 10),
        "policy_frequency": env_cfg.get("policy_frequency", 10),
        "duration": spec.horizon,
    }
    if spec.kind == "roundabout":
        # Its _rewards does `action in [0, 2]` on an array, which fails with continuous actions
        # (STACK-NOTES); the constructor already calls it, so subclass rather than patch.
        from highway_env.envs.roundabout_env import RoundaboutEnv

        class ContinuousRoundabout(RoundaboutEnv):
            def _rewards(self, action):
                return {"collision_reward": float(self.vehicle.crashed), "high_speed_reward": 0.0,
                        "lane_change_reward": 0.0, "on_road_reward": float(self.vehicle.on_road)}

        return ContinuousRoundabout(config=config)
    env = gym.make(env_id, config=config).unwrapped
    return env


def make(backend: str, name: str, raw: bool):
    from mope.envs import load_scenario, make_gym_env
    from mope.config import CONF_DIR
    from omegaconf import OmegaConf

    spec = load_scenario(name)
    env_cfg = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "env" / f"{backend}.yaml"))
    if not raw:
        return SameScenarios(make_gym_env(spec, backend=backend, env_cfg=env_cfg), spec)
    return raw_metadrive(spec) if backend == "metadrive" else raw_highway(spec, env_cfg)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backends", nargs="+", default=["metadrive", "highway"])
    parser.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    parser.add_argument("--steps", type=int, default=2000, help="steps per measurement (highway: a tenth)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    rows = []
    for backend in args.backends:
        steps = args.steps if backend == "metadrive" else max(args.steps // 10, 50)
        for name in args.scenarios:
            speeds = {"raw": [], "ours": []}
            for _ in range(args.repeats):
                for kind in ("raw", "ours"):
                    env = make(backend, name, raw=kind == "raw")
                    try:
                        speeds[kind].append(drive(env, steps))
                    finally:
                        env.close()
            raw, ours = statistics.median(speeds["raw"]), statistics.median(speeds["ours"])
            rows.append((backend, name, raw, ours, ours / raw))
            print(f"{backend:<10}{name:<14}raw {raw:8.1f}  ours {ours:8.1f}  ratio {ours / raw:5.2f}", flush=True)

    print("\n| backend | scenario | raw steps per CPU-s | mope steps per CPU-s | mope / raw |")
    print("|---|---|---:|---:|---:|")
    for backend, name, raw, ours, ratio in rows:
        print(f"| {backend} | {name} | {raw:.1f} | {ours:.1f} | {ratio:.3f} |")


if __name__ == "__main__":
    main()
