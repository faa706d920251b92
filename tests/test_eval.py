"""Closed-loop evaluation: an episode's result depends on its seed and the actor only."""

from pathlib import Path

import pytest

from mope.envs.scenarios import load_scenario
from mope.eval import EpisodeRunner
from mope.experts.checkpoint import load_policy
from mope.experts.evaluate import ExpertActor

EXPERT = Path(__file__).resolve().parents[1] / "experts" / "metadrive" / "intersection" / "policy.pt"


def _play(jobs, num_workers, fresh_env=True):
    actor = ExpertActor(load_policy(EXPERT)[0])
    with EpisodeRunner("metadrive", num_workers=num_workers, fresh_env=fresh_env) as runner:
        return [(r.scenario_seed, r.return_, r.length, r.success, r.crash) for r in runner.run(actor, jobs, progress=False)]


@pytest.mark.skipif(not EXPERT.is_file(), reason="the shipped intersection expert is not in this checkout")
def test_results_do_not_depend_on_worker_count_or_order():
    """MetaDrive carries physics state across episodes; the runner rebuilds it per episode, so the
    same seeds give identical returns in one process, in two workers, and in reverse order."""
    spec = load_scenario("intersection")
    jobs = [(spec, 100001), (spec, 100002), (spec, 100003)]
    alone = _play(jobs, num_workers=0)
    assert [r[0] for r in alone] == [100001, 100002, 100003]
    assert _play(jobs, num_workers=2) == alone
    assert _play(jobs[::-1], num_workers=0)[::-1] == alone
