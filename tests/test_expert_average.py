"""python -m mope.experts.average: the mean of a run's consecutive snapshots, as a policy file."""

import pytest
import torch
from torchrl.data import Bounded

from mope.errors import CheckpointError
from mope.experts.average import main
from mope.experts.checkpoint import load_policy, load_policy_info, save_policy
from mope.experts.labelers import ExpertActor
from mope.experts.sac import make_actor
from mope.experts.select import candidate_policies


def _save(path, seed, frames, hidden=(16,)):
    torch.manual_seed(seed)
    spec = Bounded(-1.0, 1.0, shape=(2,))
    save_policy(path, make_actor(259, spec, list(hidden)), obs_dim=259, action_low=spec.space.low,
                action_high=spec.space.high, hidden=list(hidden), activation="relu", config={"scenario": "roundabout"},
                frames=frames, eval_metrics={"eval/success": 0.5})


def test_average_is_the_elementwise_mean_of_the_window_and_loads_as_a_policy(tmp_path):
    for k, frames in enumerate((5000, 10000, 15000, 20000)):
        _save(tmp_path / "snapshots" / f"policy_{frames:08d}.pt", k, frames)
    out = main([str(tmp_path), "--frames", "10000:20000"])
    assert out == tmp_path / "averages" / "policy_avg_00010000_00020000.pt"
    info = load_policy_info(out)
    parts = [load_policy_info(tmp_path / "snapshots" / f"policy_{f:08d}.pt") for f in (10000, 15000, 20000)]
    for key, value in info["actor"].items():
        torch.testing.assert_close(value, sum(p["actor"][key] for p in parts) / 3)
    assert [a["frames"] for a in info["averaged_from"]] == [10000, 15000, 20000]  # 5000 is outside the window
    assert info["frames"] == 20000 and info["eval"] == {}
    actor, _ = load_policy(out)  # a complete policy file: the actor rebuilds and acts within its bounds
    action = ExpertActor(actor).act(torch.randn(4, 259).numpy(), range(4))
    assert action.shape == (4, 2) and (abs(action) <= 1.0).all()
    # expert_select can name it beside the snapshots
    (found,) = candidate_policies(tmp_path, ["averages/policy_avg_00010000_00020000.pt"])
    assert found[1]["frames"] == 20000


def test_averaging_one_actor_with_itself_gives_that_actor(tmp_path):
    _save(tmp_path / "snapshots" / "policy_00001000.pt", 3, 1000)
    _save(tmp_path / "snapshots" / "policy_00002000.pt", 3, 2000)  # the same weights (same seed)
    out = main([str(tmp_path), "--frames", "0:2000", "--out", str(tmp_path / "avg.pt")])
    a, b = load_policy_info(out)["actor"], load_policy_info(tmp_path / "snapshots" / "policy_00001000.pt")["actor"]
    for key in b:
        torch.testing.assert_close(a[key], b[key])


def test_snapshots_of_different_actors_are_refused(tmp_path):
    _save(tmp_path / "snapshots" / "policy_00001000.pt", 1, 1000)
    _save(tmp_path / "snapshots" / "policy_00002000.pt", 2, 2000, hidden=(32,))
    with pytest.raises(CheckpointError, match="policy_00002000.pt: `hidden` differs"):
        main([str(tmp_path), "--frames", "0:2000"])


def test_a_window_with_fewer_than_two_snapshots_names_the_flag_and_what_exists(tmp_path):
    _save(tmp_path / "snapshots" / "policy_00001000.pt", 1, 1000)
    _save(tmp_path / "snapshots" / "policy_00002000.pt", 2, 2000)
    with pytest.raises(ValueError, match=r"--frames 1500:9000: 1 snapshot.*1000–2000"):
        main([str(tmp_path), "--frames", "1500:9000"])
    with pytest.raises(SystemExit, match="FIRST:LAST"):
        main([str(tmp_path), "--frames", "1500"])
    with pytest.raises(FileNotFoundError, match="snapshots does not exist"):
        main([str(tmp_path / "none"), "--frames", "0:1"])
