"""stage=expert_eval: an expert's held-out rates, written next to its policy."""

import json

import pytest

from mope.config import ConfigError, compose
from mope.run import run


def test_expert_eval_writes_rates_next_to_the_policy(tmp_path, random_experts):
    policy = random_experts / "circular" / "policy.pt"
    cfg = compose(["stage=expert_eval", "scenario=circular", f"expert_eval.policy={policy}",
                   "expert_eval.episodes=3", "expert_eval.num_workers=0", f"+run_dir={tmp_path}"])
    out = run(cfg)
    saved = json.loads((policy.parent / "eval.json").read_text())
    assert saved == json.loads((tmp_path / "expert_eval.json").read_text()) == json.loads(json.dumps(out))
    assert saved["episodes"] == 3 and saved["eval_seeds"] == [100000, 100003]
    for k in ("success", "crash", "out_of_road", "timeout"):
        assert 0.0 <= saved[k] <= 1.0
    # every episode ends by arrival, crash, leaving the road or time-out (crash and out of road may coincide)
    assert saved["success"] + saved["timeout"] + saved["crash"] + saved["out_of_road"] >= 1.0 - 1e-9


def test_expert_eval_refuses_a_bad_episode_count(tmp_path, random_experts):
    cfg = compose(["stage=expert_eval", "expert_eval.episodes=0", f"+run_dir={tmp_path}"])
    with pytest.raises(ConfigError, match="`expert_eval.episodes`"):
        run(cfg)
