"""Closed-loop evaluation throughput against raw simulator stepping, in one run.

Plays the same held-out episodes of one scenario with its shipped expert three ways and prints env
steps per second of each and their ratio to the raw loop:

- ``raw``: this process builds the env (``make_gym_env``) once per episode, resets it to the
  episode's seed and steps it with the expert's action, nothing else (the simulator's own cost);
- ``runner, in process``: ``EpisodeRunner(num_workers=0)``, what evaluation does minus the worker
  processes (per-step bookkeeping, outcome flags, segment info);
- ``runner, 1 worker``: ``EpisodeRunner(num_workers=1)``, the simulator in a worker process and one
  pipe round trip per step (the default evaluation path, per worker).

Rounds alternate between the three so that machine load hits them alike; each figure is the best
round. The issue's goal: the closed loop at >= 0.8x raw.

    python benchmarks/eval_throughput.py                                  # MetaDrive intersection, 3 episodes x 2 rounds
    python benchmarks/eval_throughput.py --scenario roundabout --episodes 5 --rounds 3
"""

from __future__ import annotations

import time

import numpy as np
from _expert_episodes import parse_args, scenario_and_expert

from mope.envs.factory import make_gym_env
from mope.eval import EpisodeRunner, eval_jobs


def raw(backend: str, env_cfg: dict, spec, actor, jobs) -> tuple[float, int]:
    """Seconds and steps of the bare loop: build, reset, step with the expert, close."""
    steps, t = 0, time.perf_counter()
    for _, seed in jobs:
        env = make_gym_env(spec.to_dict(), backend=backend, split="eval", env_cfg=env_cfg)
        obs, _ = env.reset(options={"scenario_seed": int(seed)})
        done = False
        while not done:
            obs, _, terminated, truncated, _ = env.step(actor.act(np.asarray(obs, np.float32)[None], [0])[0])
            steps += 1
            done = terminated or truncated
        env.close()
    return time.perf_counter() - t, steps


def runner(backend: str, env_cfg: dict, actor, jobs, workers: int) -> tuple[float, int]:
    t = time.perf_counter()
    with EpisodeRunner(backend, env_cfg, num_workers=workers) as r:
        results = r.run(actor, jobs, progress=False)
    return time.perf_counter() - t, sum(x.length for x in results)


def main() -> None:
    a = parse_args(__doc__, episodes=3)
    spec, env_cfg, actor = scenario_and_expert(a.backend, a.scenario)
    jobs = eval_jobs([spec], a.episodes)
    ways = {"raw": lambda: raw(a.backend, env_cfg, spec, actor, jobs),
            "runner, in process": lambda: runner(a.backend, env_cfg, actor, jobs, 0),
            "runner, 1 worker": lambda: runner(a.backend, env_cfg, actor, jobs, 1)}
    best: dict[str, float] = {}
    for _ in range(a.rounds):
        for name, fn in ways.items():
            sec, n = fn()
            best[name] = max(best.get(name, 0.0), n / sec)
    print(f"{a.backend} {a.scenario}: {a.episodes} held-out episodes, best of {a.rounds} rounds (env build included)")
    for name, rate in best.items():
        print(f"  {name:<20} {rate:8.1f} steps/s   {rate / best['raw']:.2f}x raw")


if __name__ == "__main__":
    main()
