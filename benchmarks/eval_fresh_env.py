"""Evaluation cost of rebuilding the simulator for every episode (``EpisodeRunner(fresh_env=True)``,
the default since the evaluation became order-independent) against reusing it (``fresh_env=False``).

Both modes play the same held-out episodes of one scenario with its shipped expert in this process
(``num_workers=0``), alternating rounds so machine load hits both alike; the ratio is the best
round of each. ``fresh_env=False`` is faster but lets MetaDrive carry physics state from one
episode into the next (see ``mope/eval.py``).

    python benchmarks/eval_fresh_env.py                       # MetaDrive intersection, 4 episodes × 2 rounds
    python benchmarks/eval_fresh_env.py --backend highway --scenario roundabout --episodes 10
"""

from __future__ import annotations

import time

from _expert_episodes import parse_args, scenario_and_expert

from mope.eval import EpisodeRunner, eval_jobs


def play(backend: str, env_cfg: dict, spec, actor, episodes: int, fresh: bool) -> tuple[float, int]:
    """Seconds and env steps to play ``episodes`` held-out episodes (simulator start-up included)."""
    t = time.perf_counter()
    with EpisodeRunner(backend, env_cfg, num_workers=0, fresh_env=fresh) as runner:
        results = runner.run(actor, eval_jobs([spec], episodes), progress=False)
    return time.perf_counter() - t, sum(r.length for r in results)


def main() -> None:
    a = parse_args(__doc__, episodes=4)
    spec, env_cfg, actor = scenario_and_expert(a.backend, a.scenario)
    best = {True: float("inf"), False: float("inf")}
    steps = {}
    for _ in range(a.rounds):
        for fresh in (False, True):
            sec, n = play(a.backend, env_cfg, spec, actor, a.episodes, fresh)
            best[fresh] = min(best[fresh], sec)
            steps[fresh] = n
    assert steps[True] == steps[False] or a.backend == "metadrive", steps  # highway-env is order-independent
    per = {f: 1000 * best[f] / a.episodes for f in best}
    print(f"{a.backend} {a.scenario}: {a.episodes} episodes, best of {a.rounds} rounds")
    print(f"  reused simulator (fresh_env=False): {best[False]:.2f} s  ({per[False]:.0f} ms/episode, {steps[False]} steps)")
    print(f"  rebuilt per episode (fresh_env=True): {best[True]:.2f} s  ({per[True]:.0f} ms/episode, {steps[True]} steps)")
    print(f"  ratio fresh / reused: {best[True] / best[False]:.2f}x  "
          f"(rebuild overhead ≈ {(best[True] - best[False]) / max(a.episodes - 1, 1):.2f} s per extra episode)")


if __name__ == "__main__":
    main()
