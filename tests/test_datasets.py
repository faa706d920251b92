"""Expert datasets on the toy task: collect, reuse, exact round trip, clear errors on damage."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict

from conftest import write_toy_expert
from mope.config import compose
from mope.experts.datasets import DatasetError, dataset_for, dataset_path, load_dataset, write_dataset


@pytest.fixture
def toy_expert(tmp_path):
    """A hand-set toy "expert": action = tanh(-2 d), so it drives to the target (no training)."""
    path = tmp_path / "expert" / "policy.pt"
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_toy_expert(path)


def toy_cfg(tmp_path, expert, *overrides):
    return compose(["stage=collect", "env=toy", "~logger", f"dataset.root={tmp_path / 'datasets'}",
                    f"dataset.expert={expert}", "dataset.transitions=120", *overrides])


def test_collect_then_reuse(tmp_path, toy_expert, monkeypatch):
    cfg = toy_cfg(tmp_path, toy_expert)
    path = dataset_for(cfg)
    data = load_dataset(path, obs_dim=4, action_dim=1)
    meta = json.loads((path / "meta.json").read_text())
    assert data.shape == (120,) and meta["sizes"]["transitions"] == 120
    assert bool(data["success"].all())  # only successful episodes are kept by default
    assert meta["expert"]["sha256"] and 0 < meta["success_rate"] <= 1
    torch.testing.assert_close(data["action"], torch.tanh(-2 * data["observation"][:, :1]))
    assert torch.all(data["episode"][1:] >= data["episode"][:-1])

    import mope.experts.datasets as datasets

    monkeypatch.setattr(datasets, "collect", lambda *a, **k: pytest.fail("an unchanged dataset was collected again"))
    assert dataset_for(cfg) == path
    changed = toy_cfg(tmp_path, toy_expert, "dataset.noise_std=0.1")
    assert dataset_path(changed) != path


def test_dataset_round_trips_exactly(tmp_path):
    n = 37
    data = TensorDict(
        observation=torch.randn(n, 6), action=torch.rand(n, 2) * 2 - 1, action_loc=torch.randn(n, 2),
        action_scale=torch.rand(n, 2), reward=torch.randn(n, 1), done=torch.rand(n, 1) < 0.2,
        success=torch.rand(n) < 0.5, episode=torch.arange(n) // 10, scenario=torch.full((n,), 2), batch_size=[n])
    write_dataset(data, {"scenario": "roundabout"}, tmp_path / "ds")
    back = load_dataset(tmp_path / "ds")
    assert set(back.keys()) == set(data.keys())
    for key in data.keys():
        assert back[key].dtype == data[key].dtype
        assert torch.equal(back[key], data[key]), key


@pytest.fixture
def written(tmp_path):
    n = 20
    data = TensorDict(
        observation=torch.randn(n, 4), action=torch.rand(n, 1), action_loc=torch.randn(n, 1),
        action_scale=torch.rand(n, 1), reward=torch.randn(n, 1), done=torch.zeros(n, 1, dtype=torch.bool),
        success=torch.ones(n, dtype=torch.bool), episode=torch.zeros(n, dtype=torch.int64),
        scenario=torch.zeros(n, dtype=torch.int64), batch_size=[n])
    path = tmp_path / "ds"
    write_dataset(data, {}, path)
    return path


def test_truncated_file_is_named(written):
    file = written / "data" / "observation.memmap"
    with open(file, "r+b") as f:
        f.truncate(file.stat().st_size // 2)
    with pytest.raises(DatasetError, match=r"observation\.memmap is truncated"):
        load_dataset(written)


def test_wrong_observation_size_is_refused(written):
    with pytest.raises(DatasetError, match="obs_dim=4 but 259 is needed"):
        load_dataset(written, obs_dim=259)


def test_missing_key_is_named(written):
    meta_path = written / "meta.json"
    meta = json.loads(meta_path.read_text())
    del meta["keys"]["action_loc"]
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="'action_loc' is missing"):
        load_dataset(written)


def test_missing_data_file_is_named(written):
    (written / "data" / "action.memmap").unlink()
    with pytest.raises(DatasetError, match=r"action\.memmap is missing"):
        load_dataset(written)


def test_missing_dataset_is_named(tmp_path):
    with pytest.raises(DatasetError, match="meta.json is missing"):
        load_dataset(tmp_path / "nothing")


def test_bad_dataset_config_names_the_key(tmp_path, toy_expert):
    from mope.config import ConfigError

    with pytest.raises(ConfigError, match=r"dataset\.transitions"):
        dataset_for(toy_cfg(tmp_path, toy_expert, "dataset.transitions=0"))


def test_missing_expert_says_how_to_train_it(tmp_path):
    with pytest.raises(FileNotFoundError, match="stage=expert"):
        dataset_for(toy_cfg(tmp_path, tmp_path / "no_expert.pt"))


@pytest.mark.slow
def test_smoke_metadrive_expert_then_dataset(tmp_path):
    """Smoke test (slow, ~2 min): a tiny MetaDrive expert run, its resume, and a dataset from it."""
    from mope.run import run

    common = ["env=metadrive", "scenario=intersection", "~logger", f"expert.out_dir={tmp_path / 'expert'}",
              f"+run_dir={tmp_path}", "expert.progress_bar=false", "expert.warmup_frames=100",
              "expert.frames_per_batch=100", "expert.eval.every_frames=200", "expert.eval.episodes=1",
              "expert.checkpoint_every_frames=200", "expert.batch_size=32", "expert.demonstrations.episodes=1"]
    first = run(compose(["stage=expert", "expert.frames=200", *common]))
    assert first["frames"] == 200
    resumed = run(compose(["stage=expert", "expert.frames=300", *common]))
    assert resumed["frames"] == 300
    out = run(compose(["stage=collect", *common, f"dataset.root={tmp_path / 'datasets'}", "dataset.transitions=50",
                       "dataset.only_success=false", "dataset.expert=trained"]))
    data = load_dataset(out["path"], obs_dim=259, action_dim=2)
    assert data.shape == (50,)


def test_expert_auto_prefers_shipped_then_trained_and_errors_name_the_key(tmp_path, toy_expert, monkeypatch):
    """``dataset.expert``: auto = shipped if the repo has one, else the trained one; a missing one
    raises an error naming the key and the command that trains it."""
    import shutil

    from mope.experts import datasets

    shipped_root = tmp_path / "shipped"
    monkeypatch.setattr(datasets, "SHIPPED_EXPERTS", shipped_root)
    trained_dir = tmp_path / "trained"
    base = ["stage=collect", "env=toy", "~logger", f"expert.out_dir={trained_dir}"]
    with pytest.raises(FileNotFoundError, match=r"dataset\.expert.*stage=expert"):
        datasets.expert_policy_path(compose([*base, "dataset.expert=auto"]))
    trained_dir.mkdir()
    shutil.copy(toy_expert, trained_dir / "policy.pt")
    assert datasets.expert_policy_path(compose([*base, "dataset.expert=auto"])) == trained_dir / "policy.pt"
    shipped = datasets.shipped_expert("toy", "intersection")
    shipped.parent.mkdir(parents=True)
    shutil.copy(toy_expert, shipped)
    assert datasets.expert_policy_path(compose([*base, "dataset.expert=auto"])) == shipped
    assert datasets.expert_policy_path(compose([*base, "dataset.expert=trained"])) == trained_dir / "policy.pt"
    assert datasets.expert_policy_path(compose([*base, "dataset.expert=shipped"])) == shipped
    assert datasets.expert_policy_path(compose([*base, f"dataset.expert={toy_expert}"])) == toy_expert
    with pytest.raises(FileNotFoundError, match=r"dataset\.expert"):
        datasets.expert_policy_path(compose([*base, f"dataset.expert={tmp_path / 'nope.pt'}"]))


def test_shipped_experts_load_and_match_their_eval_json():
    """Every shipped expert loads safely, and its eval.json names its own sha256 and >= 100 episodes."""
    from mope.experts.checkpoint import file_sha256, load_policy
    from mope.experts.datasets import SHIPPED_EXPERTS

    policies = sorted(SHIPPED_EXPERTS.glob("*/*/policy.pt"))
    if not policies:
        pytest.skip("no shipped experts in this checkout")
    for path in policies:
        actor, info = load_policy(path)
        meta = json.loads((path.parent / "eval.json").read_text())
        assert meta["policy_sha256"] == file_sha256(path), path
        assert meta["episodes"] >= 100 and meta["scenario"] == path.parent.name and meta["backend"] == path.parent.parent.name
        obs = torch.rand(4, 259)
        td = actor(TensorDict({"observation": obs}, batch_size=[4]))
        assert td["action"].shape == (4, 2) and td["action"].abs().max() <= 1.0


def test_dart_collection_labels_the_clean_action_and_executes_the_noisy_one(tmp_path, toy_expert):
    """DART (``dataset.noise_std``): the env moves by the noisy action, the stored label is the
    expert's clean mean action. On the toy task the executed action is readable from the next
    observation: d' = d + max_move · a."""
    cfg = toy_cfg(tmp_path, toy_expert, "dataset.noise_std=0.3", "dataset.only_success=false",
                  "dataset.transitions=200")
    data = load_dataset(dataset_for(cfg), obs_dim=4, action_dim=1)
    d = data["observation"][:, 0]
    torch.testing.assert_close(data["action"][:, 0], torch.tanh(-2 * d))  # the clean label, every row
    same_episode = (data["episode"][1:] == data["episode"][:-1]) & ~data["done"][:-1, 0]
    executed = ((d[1:] - d[:-1]) / cfg.env.max_move)[same_episode]
    label = data["action"][:-1, 0][same_episode]
    assert same_episode.sum() > 50
    gap = (executed - label).abs()
    assert float(gap.mean()) > 0.1  # the executed action carries the noise ...
    assert float((executed - label).std()) == pytest.approx(0.3, abs=0.1)  # ... of about noise_std
    # without noise the executed action is the label
    clean = load_dataset(dataset_for(toy_cfg(tmp_path, toy_expert, "dataset.only_success=false",
                                             "dataset.transitions=200")), obs_dim=4, action_dim=1)
    dc = clean["observation"][:, 0]
    same = (clean["episode"][1:] == clean["episode"][:-1]) & ~clean["done"][:-1, 0]
    torch.testing.assert_close(((dc[1:] - dc[:-1]) / cfg.env.max_move)[same], clean["action"][:-1, 0][same],
                               atol=1e-5, rtol=1e-5)


def test_collection_says_what_it_collects_and_the_bar_is_not_part_of_the_key(tmp_path, toy_expert, capsys):
    cfg = toy_cfg(tmp_path, toy_expert)
    path = dataset_for(cfg)
    out, err = capsys.readouterr()
    assert f"collecting intersection on toy: 120 transitions from {toy_expert}" in out
    assert f"collected intersection: 120 transitions" in out and str(path) in out
    assert "collect intersection" in err and "120/120" in err  # the progress bar, on stderr
    # the bar switched off is the same dataset (reused, with one line saying so), and draws no bar
    quiet = toy_cfg(tmp_path, toy_expert, "dataset.progress_bar=false")
    assert dataset_path(quiet) == path and dataset_for(quiet) == path
    out, err = capsys.readouterr()
    assert out.strip() == f"dataset of intersection: {path} (120 transitions, collected before)" and err == ""
