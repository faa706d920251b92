"""stage=expert_select: rank snapshots on one block of held-out seeds, quote the winner on the next."""

import json

import pytest
import torch
from torchrl.data import Bounded

from mope.config import ConfigError, compose
from mope.experts.checkpoint import file_sha256, save_policy
from mope.experts.sac import make_actor
from mope.run import run


def _save(path, seed, frames, success):
    torch.manual_seed(seed)
    spec = Bounded(-1.0, 1.0, shape=(2,))
    save_policy(path, make_actor(259, spec, [16]), obs_dim=259, action_low=spec.space.low, action_high=spec.space.high,
                hidden=[16], activation="relu", config={}, frames=frames,
                eval_metrics={"eval/success": success, "eval/return": float(seed)})


def test_expert_select_plays_the_top_candidates_and_ships_the_winner(tmp_path, monkeypatch):
    from mope.experts import datasets

    monkeypatch.setattr(datasets, "SHIPPED_EXPERTS", tmp_path / "shipped")
    out = tmp_path / "expert"
    _save(out / "snapshots" / "policy_00001000.pt", 1, 1000, 0.9)
    _save(out / "snapshots" / "policy_00002000.pt", 2, 2000, 0.1)  # ranked last: never played
    _save(out / "snapshots" / "policy_00003000.pt", 3, 3000, 0.5)
    _save(out / "policy.pt", 3, 3000, 0.95)  # the same actor as the 3000-frame snapshot, other metadata
    cfg = compose(["stage=expert_select", "scenario=circular", "~logger", f"expert.out_dir={out}",
                   "expert_select.candidates=2", "expert_select.select_episodes=2", "expert_select.report_episodes=3",
                   "expert_select.num_workers=0", f"+run_dir={tmp_path / 'run'}",
                   "scenarios.circular.horizon=150"])  # untrained actors: short episodes, same selection logic
    result = run(cfg)
    played = [c["file"] for c in result["selection"]["candidates"]]
    assert played == ["policy_00001000.pt", "policy_00003000.pt"]  # policy.pt is the 3000 actor again
    assert result["selection"]["eval_seeds"] == [100000, 100002] and result["eval_seeds"] == [100002, 100005]
    assert result["episodes"] == 3
    assert [e["seed"] for e in result["episodes_detail"]] == [100002, 100003, 100004]  # the quoted block, by episode
    best = max(result["selection"]["candidates"], key=lambda c: (c["success"], c["return_"], c["frames"]))
    assert result["source"] == best["file"]
    shipped = tmp_path / "shipped" / "metadrive" / "circular" / "policy.pt"
    assert file_sha256(shipped) == result["policy_sha256"] == file_sha256(out / "snapshots" / best["file"])
    assert json.loads((shipped.parent / "eval.json").read_text()) == json.loads(json.dumps(result))
    assert result["policy"] == "experts/metadrive/circular/policy.pt"


def test_expert_select_without_a_trained_expert_names_the_key(tmp_path):
    cfg = compose(["stage=expert_select", "~logger", f"expert.out_dir={tmp_path / 'none'}", f"+run_dir={tmp_path}"])
    with pytest.raises(ConfigError, match="`expert.out_dir`.*stage=expert"):
        run(cfg)


def test_expert_select_plays_the_named_files(tmp_path, monkeypatch):
    from mope.experts import datasets

    monkeypatch.setattr(datasets, "SHIPPED_EXPERTS", tmp_path / "shipped")
    out = tmp_path / "expert"
    _save(out / "snapshots" / "policy_00001000.pt", 1, 1000, 0.9)
    _save(out / "snapshots" / "policy_00002000.pt", 2, 2000, 0.1)
    base = ["stage=expert_select", "scenario=circular", "~logger", f"expert.out_dir={out}", "expert_select.select_episodes=1",
            "expert_select.report_episodes=1", "expert_select.num_workers=0", "expert_select.ship=false",
            f"+run_dir={tmp_path / 'run'}"]
    result = run(compose([*base, "expert_select.files=[snapshots/policy_00002000.pt]"]))
    assert [c["file"] for c in result["selection"]["candidates"]] == ["policy_00002000.pt"]
    assert result["policy"] == str(out / "snapshots" / "policy_00002000.pt") and not (tmp_path / "shipped").exists()
    with pytest.raises(ConfigError, match="`expert_select.files`"):
        run(compose([*base, "expert_select.files=[snapshots/nope.pt]"]))
