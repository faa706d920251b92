"""``stage=demo``: build every configured scenario on the chosen backend and drive it once.

A first look at the simulators with no learning involved: each scenario is driven by the
backend's scripted lane-following driver (privileged state) and the outcome is printed.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from omegaconf import DictConfig

from mope.config import to_container
from mope.envs.factory import make_gym_env
from mope.envs.scenarios import scenario_from_config


def drive_episode(env, seed: int, max_steps: int) -> dict:
    """Drives one episode with ``env.scripted_action()`` and returns its outcome."""
    obs, info = env.reset(seed=seed)
    ret, steps, start = 0.0, 0, time.perf_counter()
    terminated = truncated = False
    while not (terminated or truncated) and steps < max_steps:
        obs, reward, terminated, truncated, info = env.step(env.scripted_action())
        ret += reward
        steps += 1
    outcome = next((k for k in ("success", "crash", "out_of_road", "timeout") if bool(info[k])), "unfinished")
    return dict(
        scenario_seed=int(env.unwrapped.scenario_seed), outcome=outcome, steps=steps, return_=round(ret, 3),
        route_completion=round(float(info["route_completion"]), 3),
        steps_per_s=round(steps / max(time.perf_counter() - start, 1e-9), 1),
    )


def run_demo(cfg: DictConfig, run_dir: Path) -> dict:
    """Drives ``cfg.demo.episodes`` episodes of each scenario in ``cfg.demo.scenarios``."""
    env_cfg = to_container(cfg.env)
    backend = env_cfg.pop("backend")
    results = {}
    print(f"mope demo on {backend}: {cfg.demo.episodes} episode(s) per scenario, driven by the backend's scripted "
          "driver (privileged lane following that does not yield, so it crashes in traffic: the outcomes show "
          "live scenarios, not a learned policy)")
    print(f"{'scenario':<14}{'seed':>8}  {'outcome':<12}{'steps':>6}{'return':>9}{'route':>7}{'steps/s':>9}")
    for name in cfg.demo.scenarios:
        spec = scenario_from_config(cfg, name)
        env = make_gym_env(spec, backend=backend, split="eval", env_cfg=env_cfg)
        try:
            results[name] = []
            for ep in range(int(cfg.demo.episodes)):
                r = drive_episode(env, seed=int(cfg.seed) + ep, max_steps=int(cfg.demo.max_steps))
                results[name].append(r)
                print(f"{name:<14}{r['scenario_seed']:>8}  {r['outcome']:<12}{r['steps']:>6}{r['return_']:>9.2f}"
                      f"{r['route_completion']:>7.2f}{r['steps_per_s']:>9.1f}")
        finally:
            env.close()
    out = run_dir / "demo.json"
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"backend": backend, "results": results}, indent=2))
    tmp.replace(out)
    print(f"wrote {out}")
    return results
