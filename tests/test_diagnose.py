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
