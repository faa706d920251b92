"""Policy networks: progressive columns (eq. 10), the gate (eqs. 11–12), eq. 14, heads, configs."""

from __future__ import annotations

import time

import pytest
import torch
from hydra.utils import instantiate
from tensordict import TensorDict

from mope.methods import make_method
from mope.cl_baselines.train import fit_task
from mope.config import ConfigError, compose
from mope.modules import (
    MoPENet,
    ProgressiveColumns,
    least_squares_output_update,
    make_policy,
)
from mope.replay import make_task_buffer

OBS, ACT = 11, 2


def _data(n: int, shift: float, seed: int) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(n, OBS, generator=g) + shift
    return TensorDict({"observation": obs, "action": torch.tanh(obs[:, :ACT] - shift)}, [n])


def test_progressive_columns_match_eq10_by_hand():
    torch.manual_seed(0)
    cols = ProgressiveColumns(OBS, ACT, hidden_sizes=[5, 4], num_experts=2, zero_init_output=False)
    x = torch.randn(3, OBS)
    c0, c1 = cols.columns
    h0_1 = torch.relu(c0[0](x))
    h1_1 = torch.relu(c1[0](x))
    h0_2 = torch.relu(c0[1](h0_1))
    # Column 1's layer-2 weight is [U_10 | V_1] over [h_0^1, h_1^1].
    U, V = c1[1].weight[:, :5], c1[1].weight[:, 5:]
    h1_2 = torch.relu(h0_1 @ U.T + h1_1 @ V.T + c1[1].bias)
    y0 = c0[2](h0_2)
    y1 = h0_2 @ c1[2].weight[:, :4].T + h1_2 @ c1[2].weight[:, 4:].T + c1[2].bias
    out = cols(x)
    assert out.shape == (3, 2, ACT)
    torch.testing.assert_close(out[:, 0], y0)
    torch.testing.assert_close(out[:, 1], y1)


@pytest.mark.parametrize("name", ["mope", "pen"])
def test_zero_init_output_false_keeps_the_default_init_and_old_identities_keep_resuming(name):
    """``policy.zero_init_output=false``: every column's output layer is PyTorch's default (as the MLP's), so a
    column acts at creation; the default (true) stays out of a run's identity, so folders written before the key
    existed still resume; a non-boolean is refused naming the key."""
    from mope.results import learner_identity

    torch.manual_seed(0)
    policy = make_policy(name, OBS, ACT, hidden_sizes=[16, 16], zero_init_output=False)
    policy.add_expert()
    raw = policy.module.columns(torch.rand(8, OBS))
    assert torch.count_nonzero(raw[:, 0]) > 0 and torch.count_nonzero(raw[:, 1]) > 0
    out = policy.module.columns.columns[0][-1].weight
    assert 0 < float(out.abs().max()) <= 1 / 16 ** 0.5  # nn.Linear's default: uniform in ±1/√fan_in

    assert "zero_init_output" not in learner_identity(compose([f"method={name}"]))["policy"]
    off = compose([f"method={name}", "policy.zero_init_output=false"])
    assert learner_identity(off)["policy"]["zero_init_output"] is False
    with pytest.raises(ConfigError, match="policy.zero_init_output"):
        make_policy(name, OBS, ACT, hidden_sizes=[16], zero_init_output="no")


@pytest.mark.parametrize("name", ["mope", "pen"])
def test_zero_init_output_later_keeps_column_0_at_the_default_and_zeroes_every_later_column(name):
    """``policy.zero_init_output=later``: column 0 is the ``false`` column bitwise (same seed), every later column's
    output layer starts at exactly 0 while its hidden layers are ``false``'s; recorded in the identity."""
    from mope.results import learner_identity

    nets = {}
    for mode in (False, "later"):
        torch.manual_seed(0)
        nets[mode] = make_policy(name, OBS, ACT, hidden_sizes=[16, 16], zero_init_output=mode).module
        nets[mode].add_expert()
        nets[mode].add_expert()
    off, later = (nets[m].columns.columns for m in (False, "later"))
    for a, b in zip(off[0].parameters(), later[0].parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert float(later[0][-1].weight.abs().max()) > 0
    for k in (1, 2):
        assert torch.count_nonzero(later[k][-1].weight) == 0 and torch.count_nonzero(later[k][-1].bias) == 0
        for a, b in zip(off[k][:-1].parameters(), later[k][:-1].parameters()):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
    raw = nets["later"].columns(torch.rand(8, OBS))
    assert torch.count_nonzero(raw[:, 0]) > 0 and torch.count_nonzero(raw[:, 1:]) == 0

    cfg = compose([f"method={name}", "policy.zero_init_output=later"])
    assert learner_identity(cfg)["policy"]["zero_init_output"] == "later"
    for bad in ("yes", 1):
        with pytest.raises(ConfigError, match="policy.zero_init_output"):
            make_policy(name, OBS, ACT, hidden_sizes=[16], zero_init_output=bad)


@pytest.mark.parametrize("name", ["mope", "pen"])
def test_new_column_outputs_zero_at_creation(name):
    torch.manual_seed(0)
    policy = make_policy(name, OBS, ACT, hidden_sizes=[16, 16])
    td = TensorDict({"observation": torch.rand(8, OBS)}, [8])
    # Make the first column non-trivial, as after training task 0.
    with torch.no_grad():
        for p in policy.module.columns.columns[0].parameters():
            p.normal_()
    policy.freeze()
    policy.add_expert()
    out = policy(td.copy())
    raw = policy.module.columns(td["observation"])
    assert torch.count_nonzero(raw[:, 0]) > 0
    assert torch.equal(raw[:, -1], torch.zeros_like(raw[:, -1]))
    if name == "mope":
        assert torch.equal(out["expert_actions"][:, -1], torch.zeros(8, ACT))
    else:
        assert torch.equal(out["action"], torch.zeros(8, ACT))


def test_frozen_column_is_bit_identical_and_gets_no_gradient():
    torch.manual_seed(0)
    policy = make_policy("mope", OBS, ACT, hidden_sizes=[16, 16])
    method = make_method("mope")
    buffers = [make_task_buffer(_data(64, s, s), seed=s) for s in range(3)]
    snapshots = []
    for task, buffer in enumerate(buffers):
        policy = method.before_task(task, policy)
        gate_before = policy.module.gate.linear.weight.detach().clone()
        fit_task(policy, method, method.train_data(task, buffer, None), steps=20, batch_size=16, lr=1e-2)
        if task > 0:
            assert not torch.equal(gate_before, policy.module.gate.linear.weight[:, : gate_before.shape[1]])
        method.after_task(task, policy, buffer)
        snapshots.append({k: v.clone() for k, v in policy.module.columns.columns[task].state_dict().items()})
    assert policy.module.num_experts == 3
    for task, snap in enumerate(snapshots):
        now = policy.module.columns.columns[task].state_dict()
        assert all(torch.equal(now[k], snap[k]) for k in snap), f"column {task} changed"
    # One more backward pass: frozen columns get no gradient, the gate does.
    policy.module.add_expert()
    out = policy(TensorDict({"observation": torch.rand(4, OBS)}, [4]))
    out["action"].sum().backward()
    for task in range(3):
        for p in policy.module.columns.columns[task].parameters():
            assert not p.requires_grad and p.grad is None
    assert policy.module.gate.linear.weight.grad is not None
    assert policy.module.columns.columns[3][-1].weight.grad is not None


@pytest.mark.parametrize("gate_input", ["state", "actions", "both"])
def test_gate_weights_sum_to_one_and_gate_grows_keeping_old_rows(gate_input):
    torch.manual_seed(0)
    net = MoPENet(OBS, ACT, hidden_sizes=[8], num_experts=2, gate_input=gate_input)
    with torch.no_grad():
        net.gate.linear.weight.normal_()
        net.gate.linear.bias.normal_()
    old_w = net.gate.linear.weight.detach().clone()
    old_b = net.gate.linear.bias.detach().clone()
    net.add_expert()
    assert net.gate.num_experts == 3
    torch.testing.assert_close(net.gate.linear.weight[:2, : old_w.shape[1]], old_w)
    torch.testing.assert_close(net.gate.linear.bias[:2], old_b)
    for obs in (torch.rand(5, OBS) * 10, torch.rand(OBS)):  # batched and batch-1 unbatched
        action, weights, experts, _ = net(obs)
        assert weights.shape == (*obs.shape[:-1], 3) and experts.shape == (*obs.shape[:-1], 3, ACT)
        torch.testing.assert_close(weights.sum(-1), torch.ones(obs.shape[:-1]))
        assert (weights >= 0).all()
        torch.testing.assert_close(action, (weights.unsqueeze(-1) * experts).sum(-2))


def test_new_expert_prior_sets_its_initial_share():
    net = MoPENet(OBS, ACT, hidden_sizes=[8], num_experts=2, new_expert_prior=0.1)
    net.add_expert()
    _, weights, _, _ = net(torch.rand(4, OBS))
    torch.testing.assert_close(weights[:, -1], torch.full((4,), 0.1))
    with pytest.raises(ConfigError, match="new_expert_prior"):
        MoPENet(OBS, ACT, new_expert_prior=1.5)


@pytest.mark.parametrize("name", ["mlp", "pen", "mope", "owl"])
@pytest.mark.parametrize("squash", ["tanh", "clamp"])
def test_policies_are_tensordict_modules_with_actions_in_range(name, squash):
    torch.manual_seed(0)
    policy = make_policy(name, OBS, ACT, hidden_sizes=[16], squash=squash)
    with torch.no_grad():
        for p in policy.parameters():
            p.mul_(50)
    obs = torch.randn(32, OBS) * 10
    td = TensorDict({"observation": obs}, [32])
    out = policy(td)
    assert out is td and out["action"].shape == (32, ACT)
    assert out["action"].abs().max() <= 1.0
    assert set(policy.out_keys) == set(type(policy.module).out_keys)
    if name == "mope":
        assert out["gate_weights"].shape == (32, 1)


def test_same_seed_gives_identical_actions():
    obs = TensorDict({"observation": torch.rand(4, OBS)}, [4])
    actions = []
    for _ in range(2):
        torch.manual_seed(3)
        policy = make_policy("mope", OBS, ACT, hidden_sizes=[8])
        policy.add_expert()
        with torch.no_grad():
            policy.module.columns.columns[1][-1].weight.normal_()
        actions.append(policy(obs.copy())["action"])
    assert torch.equal(actions[0], actions[1])


def test_multihead_heads_are_selected_by_index():
    torch.manual_seed(0)
    policy = make_policy("owl", OBS, ACT, hidden_sizes=[16, 8])
    assert policy.add_head() == 1 and policy.num_heads == 2
    obs = torch.rand(6, OBS)
    all_heads = policy.module.all_heads(obs)
    for h in range(2):
        policy.set_head(h)
        torch.testing.assert_close(policy(TensorDict({"observation": obs}, [6]))["action"], all_heads[:, h])
    assert not torch.allclose(all_heads[:, 0], all_heads[:, 1])
    with pytest.raises(ConfigError):
        policy.set_head(5)


def test_least_squares_update_reaches_the_least_squares_optimum():
    torch.manual_seed(0)
    net = MoPENet(OBS, ACT, hidden_sizes=[32], squash="none")
    obs = torch.rand(200, OBS)
    target = torch.randn(200, ACT) * 0.3
    mse = least_squares_output_update(net, obs, target, ridge=1e-8)
    with torch.no_grad():
        _, hidden = net.columns(obs, return_hidden=True)
    phi = torch.cat([hidden, torch.ones(200, 1)], -1).double()
    best = torch.linalg.pinv(phi) @ target.double()  # minimum-norm least squares (Φ may be rank-deficient)
    best_mse = (phi @ best - target.double()).pow(2).sum(-1).mean()
    assert float(mse) == pytest.approx(float(best_mse), rel=1e-3, abs=1e-6)
    assert float(mse) < float(target.pow(2).sum(-1).mean())  # better than the zero start


def test_least_squares_update_refuses_a_frozen_expert():
    net = MoPENet(OBS, ACT, hidden_sizes=[8])
    net.freeze()
    with pytest.raises(ConfigError, match="frozen"):
        least_squares_output_update(net, torch.rand(4, OBS), torch.zeros(4, ACT))


def test_batch1_action_latency_three_experts_width256():
    """Loose check (goal ≤ 1 ms; benchmarks/continual_speed.py measures): a 5x margin for a busy CPU."""
    policy = make_policy("mope", 259, 2, hidden_sizes=[256, 256])
    policy.add_expert()
    policy.add_expert()
    td = TensorDict({"observation": torch.rand(259)}, [])
    times = []
    with torch.no_grad():
        for _ in range(60):
            t = time.perf_counter()
            policy(td)
            times.append(time.perf_counter() - t)
    assert sorted(times)[len(times) // 2] < 5e-3


@pytest.mark.parametrize("name", ["mlp", "pen", "mope", "owl"])
def test_policy_configs_compose_and_instantiate(name):
    cfg = compose([f"policy={name}"])
    policy = instantiate(cfg.policy)(obs_dim=OBS, action_dim=ACT)
    out = policy(TensorDict({"observation": torch.rand(3, OBS)}, [3]))
    assert out["action"].shape == (3, ACT)
