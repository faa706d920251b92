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
    # every episode by seed, in the order played, and the rates are theirs
    detail = saved["episodes_detail"]
    assert [e["seed"] for e in detail] == [100000, 100001, 100002]
    assert saved["success"] == pytest.approx(sum(e["success"] for e in detail) / 3)
    assert saved["crash"] == pytest.approx(sum(e["crash"] for e in detail) / 3)


def test_quoting_an_expert_again_keeps_its_selection_and_earlier_quotes(tmp_path, random_experts):
    """A new quote of the same file keeps how it was chosen and the figures it replaces; a quote of
    another file (a new expert) starts afresh."""
    from mope.experts.checkpoint import file_sha256

    policy = random_experts / "circular" / "policy.pt"
    quote = policy.parent / "eval.json"
    selection = {"eval_seeds": [100000, 100100], "candidates": [{"file": "policy.pt", "success": 0.5}]}
    quote.write_text(json.dumps({"policy_sha256": file_sha256(policy), "source": "policy_best.pt", "selection": selection,
                                 "success": 0.5, "crash": 0.5, "episodes": 100, "eval_seeds": [100100, 100200]}))
    args = ["stage=expert_eval", "scenario=circular", f"expert_eval.policy={policy}", "expert_eval.episodes=2",
            "expert_eval.num_workers=0", f"+run_dir={tmp_path}"]
    run(compose(args))
    saved = json.loads(quote.read_text())
    assert saved["episodes"] == 2 and saved["source"] == "policy_best.pt" and saved["selection"] == selection
    assert saved["earlier_quotes"] == [{"success": 0.5, "crash": 0.5, "episodes": 100, "eval_seeds": [100100, 100200]}]
    run(compose(args))  # a third quote: both earlier ones, oldest first
    assert [q["episodes"] for q in json.loads(quote.read_text())["earlier_quotes"]] == [100, 2]
    quote.write_text(json.dumps({"policy_sha256": "0" * 64, "selection": selection, "success": 0.1}))
    run(compose(args))
    saved = json.loads(quote.read_text())
    assert "selection" not in saved and "earlier_quotes" not in saved


def test_each_protocol_quotes_the_expert_in_its_own_file_and_datasets_cite_it(tmp_path, random_experts):
    """protocol=paper writes eval-paper.json beside the policy and leaves eval.json (the held-out
    quote) alone; the expert record a continual run keeps is the quote of its own protocol."""
    from mope.experts.checkpoint import eval_file_name
    from mope.experts.datasets import expert_record

    assert eval_file_name("heldout") == "eval.json" and eval_file_name("paper") == "eval-paper.json"
    policy = random_experts / "circular" / "policy.pt"
    base = ["stage=expert_eval", "scenario=circular", f"expert_eval.policy={policy}", "expert_eval.num_workers=0"]
    run(compose([*base, "expert_eval.episodes=2", f"+run_dir={tmp_path / 'heldout'}"]))
    heldout = (policy.parent / "eval.json").read_text()
    out = run(compose([*base, "protocol=paper", "expert_eval.episodes=3", f"+run_dir={tmp_path / 'paper'}"]))
    assert (policy.parent / "eval.json").read_text() == heldout
    quote = json.loads((policy.parent / "eval-paper.json").read_text())
    assert quote == json.loads(json.dumps(out)) and quote["protocol"] == "paper" and quote["episodes"] == 3
    assert json.loads(heldout)["protocol"] == "heldout" and json.loads(heldout)["episodes"] == 2
    cfg = lambda *extra: compose(["scenario=circular", f"dataset.expert={policy}", *extra])  # noqa: E731
    assert expert_record(cfg())["episodes"] == 2
    assert expert_record(cfg("protocol=paper"))["episodes"] == 3


def test_expert_eval_refuses_a_bad_episode_count(tmp_path, random_experts):
    cfg = compose(["stage=expert_eval", "expert_eval.episodes=0", f"+run_dir={tmp_path}"])
    with pytest.raises(ConfigError, match="`expert_eval.episodes`"):
        run(cfg)


def test_expert_eval_offset_plays_the_next_block_of_seeds(tmp_path, random_experts):
    """offset=k plays held-out seeds k…k+n-1; write_eval_json=false leaves the policy's eval.json alone."""
    policy = random_experts / "circular" / "policy.pt"
    cfg = compose(["stage=expert_eval", "scenario=circular", f"expert_eval.policy={policy}", "expert_eval.episodes=2",
                   "expert_eval.offset=5", "expert_eval.write_eval_json=false", "expert_eval.num_workers=0",
                   f"+run_dir={tmp_path}"])
    before = (policy.parent / "eval.json").read_text() if (policy.parent / "eval.json").exists() else None
    out = run(cfg)
    assert out["eval_seeds"] == [100005, 100007] and out["episodes"] == 2
    after = (policy.parent / "eval.json").read_text() if (policy.parent / "eval.json").exists() else None
    assert after == before
    too_far = compose(["stage=expert_eval", "scenario=circular", f"expert_eval.policy={policy}", "expert_eval.episodes=2",
                       "expert_eval.offset=499", "expert_eval.num_workers=0", f"+run_dir={tmp_path}"])
    with pytest.raises(ConfigError, match="eval_seeds"):
        run(too_far)


def test_expert_eval_routed_plays_the_shipped_experts_by_segment(tmp_path):
    """`routed` evaluates case generalization's default labeler on urban: the shipped experts, each
    step driven by the expert of its segment; the shipped eval.json files stay as they are."""
    from mope.experts.datasets import shipped_expert

    shipped = {k: shipped_expert("highway", k).with_name("eval.json") for k in ("intersection", "circular", "roundabout")}
    before = {k: p.read_text() for k, p in shipped.items()}
    cfg = compose(["stage=expert_eval", "env=highway", "scenario=urban", "expert_eval.policy=routed",
                   "expert_eval.episodes=3", "expert_eval.num_workers=0", f"+run_dir={tmp_path}"])
    out = run(cfg)
    assert out["policy"] == "routed" and set(out["policy_sha256"]) == set(shipped)
    assert out["episodes"] == 3 and out["scenario"] == "urban"
    assert json.loads((tmp_path / "expert_eval.json").read_text()) == json.loads(json.dumps(out))
    assert {k: p.read_text() for k, p in shipped.items()} == before
