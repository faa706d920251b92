"""scripts/diagnose.py's dead-unit count: each ReLU output once, named, and torch.relu left as it was."""

import importlib.util
from pathlib import Path

import torch
from torch import nn

_spec = importlib.util.spec_from_file_location("diagnose", Path(__file__).parents[1] / "scripts" / "diagnose.py")
diagnose = importlib.util.module_from_spec(_spec)
_threads = torch.get_num_threads()
_spec.loader.exec_module(diagnose)  # the script pins one thread for itself; the rest of the suite keeps its own
torch.set_num_threads(_threads)


def _with_dead_units(layer: nn.Linear, dead: list[int]) -> None:
    with torch.no_grad():
        layer.weight[dead] = 0.0
        layer.bias[dead] = -1.0  # pre-activation -1 on every state: off everywhere


def test_dead_units_of_an_mlp_counted_once_per_relu_module():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(4, 8), nn.ReLU(), nn.Linear(8, 6), nn.ReLU(), nn.Linear(6, 2))
    _with_dead_units(net[0], [1, 5, 6])
    _with_dead_units(net[2], [0])
    obs = torch.randn(512, 4)
    relu = torch.relu
    text = diagnose._dead_text(net, obs)
    assert torch.relu is relu
    # nn.ReLU calls torch.relu inside: counted under the module's name, not twice
    assert text == "1 3/8, 3 1/6"


class _Direct(nn.Module):
    """Applies torch.relu itself, as progressive columns do."""

    def __init__(self) -> None:
        super().__init__()
        self.a, self.b = nn.Linear(3, 5), nn.Linear(5, 1)

    def forward(self, x):
        return self.b(torch.relu(self.a(x)))


def test_dead_units_of_direct_relu_calls():
    torch.manual_seed(0)
    net = _Direct()
    _with_dead_units(net.a, [2, 4])
    assert diagnose._dead_text(net, torch.randn(256, 3)) == "relu 1 2/5"
    assert diagnose._dead_text(nn.Linear(3, 1), torch.randn(8, 3)) == "no ReLU"


def _straight(tmp_path, scenario: str, drift: float, episodes: int = 4, steps: int = 45, target: float = 0.55):
    """A dataset whose episodes all start from one state and whose car moves ``drift`` m right per step."""
    from tensordict import TensorDict

    from mope.experts.datasets import write_dataset

    n = episodes * steps
    k = torch.arange(steps).repeat(episodes)
    obs = torch.zeros(n, 259)
    obs[:, 0] = (1.75 + drift * k) / 18  # distance to the left road edge / 18 m
    obs[:, 9] = target  # the navigation's next checkpoint
    obs[:, 19:] = torch.rand(n, 240)  # lidar: traffic differs between episodes from the first step
    action = torch.stack([torch.full((n,), drift), torch.ones(n)], -1)
    data = TensorDict({"observation": obs, "action": action, "action_loc": action, "action_scale": torch.ones(n, 2),
                       "reward": torch.zeros(n, 1), "done": (k == steps - 1).float()[:, None],
                       "success": torch.ones(n), "episode": torch.arange(episodes).repeat_interleave(steps),
                       "scenario": torch.zeros(n)}, batch_size=[n])
    out = tmp_path / scenario / "key"
    write_dataset(data, {}, out)
    return out


def test_start_lanes_finds_the_shared_start_and_where_the_experts_part(tmp_path, capsys):
    a = _straight(tmp_path, "intersection", 0.0)
    b = _straight(tmp_path, "circular", 0.1)
    diagnose.start_lanes("metadrive", str(a), str(b))
    out = capsys.readouterr().out.splitlines()
    # the ego and navigation dims are one state at step 0 in both datasets, whatever the lidar saw
    assert out[0].startswith("intersection: 1 distinct step-0") and out[0].endswith("shared with: circular")
    assert out[1].endswith("shared with: intersection")
    assert "k0: steer +0.00 acc +1.00 left 1.75 ± 0.00 m" in out[2] and "k40: steer +0.00 acc +1.00 left 1.75" in out[2]
    assert "k25: steer +0.10 acc +1.00 left 4.25 ± 0.00 m" in out[3]  # 1.75 + 25 * 0.1


def test_start_lanes_tells_different_starts_apart(tmp_path, capsys):
    a = _straight(tmp_path, "intersection", 0.0)
    b = _straight(tmp_path, "roundabout", 0.0, target=0.5)  # another checkpoint: the task shows in the first state
    diagnose.start_lanes("metadrive", str(a), str(b))
    out = capsys.readouterr().out.splitlines()
    assert out[0].endswith("shared with: none") and out[1].endswith("shared with: none")


def test_handover_counts_the_episodes_the_wrapper_calls_successes(capsys):
    """``handover`` once read MetaDrive's ``arrive_dest``, absent from our wrappers' info, and printed 0 whatever
    happened. Handing the shipped expert over to itself changes nothing, so its count must be the one the
    evaluation's own runner finds on the same seeds (here the block ``continual.eval.offset=5`` asks for)."""
    import re

    from mope.config import compose
    from mope.envs.scenarios import scenario_from_config
    from mope.eval import EpisodeRunner
    from mope.experts.labelers import Labeler

    expert = "experts/highway/intersection/policy.pt"
    diagnose.handover(expert, "0", "intersection", "10", "intersection", "3", "continual.eval.offset=5", "--trace")
    out = capsys.readouterr().out
    wins = int(re.search(r"success (\d+)/3", out).group(1))

    cfg = compose(["env=highway"])
    spec = scenario_from_config(cfg, "intersection")
    with EpisodeRunner("highway", cfg.env, num_workers=0) as runner:
        results = runner.run(Labeler(expert), [(spec, spec.eval_seeds.start + 5 + i) for i in range(3)], progress=False)
    expected = sum(r.success for r in results)
    assert expected > 0  # the shipped expert drives most held-out intersections (experts/highway/intersection/eval.json)
    assert wins == expected
    assert f"seeds {spec.eval_seeds.start + 5}-{spec.eval_seeds.start + 7}" in out
    traced = [line for line in out.splitlines() if line.startswith("seed ")]  # --trace: one line per episode
    assert [line.split(":")[0] for line in traced] == [f"seed {spec.eval_seeds.start + 5 + i}" for i in range(3)]
    assert sum(line.split(": ")[1].startswith("success") for line in traced) == wins
