"""Cost of case generalization's online scripted labels: episodes played with
``EpisodeRunner.run(privileged_label=ScriptedAction(rule))`` (the privileged driver asked for its action in every
state, as the probe episodes of ``case_generalization.labeler=scripted`` are) against the same episodes without.

The actor is the shipped intersection expert driving urban (any actor: the labels do not move the simulator, so both
modes play the same episodes; the benchmark checks their lengths). The rule is ``case_generalization.gap_acceptance``
of ``+experiment=case_generalization`` (S43). Rounds alternate the two modes so that machine load hits both alike;
the ratio is the best round of each.

    python benchmarks/labeler_cost.py                        # urban under protocol=paper, 3 episodes x 2 rounds
    python benchmarks/labeler_cost.py --protocol heldout --episodes 5
"""

from __future__ import annotations

import argparse
import time

from mope.case_generalization import scripted_rule
from mope.config import compose, to_container
from mope.envs.scenarios import scenario_from_config
from mope.eval import EpisodeRunner, eval_jobs
from mope.experts.checkpoint import load_policy
from mope.experts.datasets import shipped_expert
from mope.experts.evaluate import ExpertActor
from mope.experts.labelers import ScriptedAction


def play(env_cfg: dict, spec, actor, episodes: int, label) -> tuple[float, list[int]]:
    """Seconds and episode lengths of ``episodes`` held-out episodes (simulator start-up included)."""
    t = time.perf_counter()
    with EpisodeRunner("metadrive", env_cfg, num_workers=0) as runner:
        results = runner.run(actor, eval_jobs([spec], episodes), progress=False, privileged_label=label)
    return time.perf_counter() - t, [r.length for r in results]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--protocol", default="paper", choices=["paper", "heldout"])
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args()
    cfg = compose(["+experiment=case_generalization", "env=metadrive", f"protocol={a.protocol}",
                   "case_generalization.labeler=scripted", "scenario=urban"])
    env_cfg = to_container(cfg.env)
    env_cfg.pop("backend")
    spec = scenario_from_config(cfg)
    actor = ExpertActor(load_policy(shipped_expert("metadrive", "intersection"))[0])
    label = ScriptedAction(scripted_rule(cfg))
    best, lengths = {}, {}
    for _ in range(a.rounds):
        for mode, f in (("plain", None), ("labelled", label)):
            sec, n = play(env_cfg, spec, actor, a.episodes, f)
            best[mode] = min(best.get(mode, float("inf")), sec)
            lengths[mode] = n
    assert lengths["plain"] == lengths["labelled"], lengths  # the labels leave the episodes as they were
    steps = sum(lengths["plain"])
    print(f"metadrive urban ({a.protocol} protocol): {a.episodes} episodes, {steps} steps, best of {a.rounds} rounds")
    for mode in ("plain", "labelled"):
        print(f"  {mode:9s}: {best[mode]:.2f} s  ({1000 * best[mode] / steps:.1f} ms/step)")
    print(f"  ratio labelled / plain: {best['labelled'] / best['plain']:.2f}x  "
          f"(the labels add ≈ {1000 * (best['labelled'] - best['plain']) / steps:.1f} ms per step)")


if __name__ == "__main__":
    main()
