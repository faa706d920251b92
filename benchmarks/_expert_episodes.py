"""What the evaluation benchmarks share: the command line and a scenario with its shipped expert."""

from __future__ import annotations

import argparse

from mope.config import compose, to_container
from mope.envs.scenarios import scenario_from_config
from mope.experts.checkpoint import load_policy
from mope.experts.datasets import shipped_expert
from mope.experts.evaluate import ExpertActor


def parse_args(doc: str, episodes: int, rounds: int = 2) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=doc.split("\n")[0])
    ap.add_argument("--backend", default="metadrive", choices=["metadrive", "highway"])
    ap.add_argument("--scenario", default="intersection", choices=["intersection", "circular", "roundabout"])
    ap.add_argument("--episodes", type=int, default=episodes)
    ap.add_argument("--rounds", type=int, default=rounds)
    return ap.parse_args()


def scenario_and_expert(backend: str, scenario: str):
    """``(spec, env_cfg, actor)``: the scenario's spec, the backend's options and its shipped expert."""
    cfg = compose([f"env={backend}", f"scenario={scenario}"])
    env_cfg = to_container(cfg.env)
    env_cfg.pop("backend")
    return scenario_from_config(cfg), env_cfg, ExpertActor(load_policy(shipped_expert(backend, scenario))[0])
