"""Continual methods: losses by hand, EWC, OWL's bandit, Γ, configs, and a toy stream with a known answer."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hydra.utils import instantiate
from tensordict import TensorDict

from mope import metrics
from mope.cl_baselines import (
    ExpWeights,
    Method,
    diagonal_fisher,
    fit_task,
    gate_entropy,
    imitation_error,
    train_until_within_tolerance,
)
from mope.cl_baselines.train import forward
from mope.config import ConfigError, compose
from mope.methods import make_method, method_classes
from mope.modules import make_policy
from mope.replay import ContinualReplay, UnionSource, make_task_buffer
from mope.replay.synthetic import cluster_stream

OBS, ACT = 9, 2


def _buffer(n: int = 64, shift: float = 0.0, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, OBS, generator=g) + shift
    return make_task_buffer(
        TensorDict({"observation": obs, "action": torch.tanh(obs[:, :ACT] + shift)}, [n]), seed=seed
    )


# --- losses -----------------------------------------------------------------------------------


def _mope_batch():
    batch = TensorDict({"action": torch.tensor([[0.5, -0.5], [0.0, 1.0]])}, [2])
    experts = torch.tensor([[[0.4, -0.5], [1.0, 0.0]], [[0.0, 0.0], [0.2, 0.8]]])  # [B, M, A]
    weights = torch.tensor([[0.75, 0.25], [0.5, 0.5]])
    mixed = (weights.unsqueeze(-1) * experts).sum(-2)
    output = TensorDict({"action": mixed, "gate_weights": weights, "expert_actions": experts}, [2])
    return batch, output


def test_mope_weighted_loss_is_eq13_by_hand():
    batch, output = _mope_batch()
    # Sample 0: 0.75·(0.1² + 0²) + 0.25·(0.5² + 0.5²); sample 1: 0.5·(0² + 1²) + 0.5·(0.2² + 0.2²).
    hand = ((0.75 * 0.01 + 0.25 * 0.5) + (0.5 * 1.0 + 0.5 * 0.08)) / 2
    loss = make_method("mope", loss="weighted", schedule="joint").loss(batch, output, None)["loss_bc"]
    assert float(loss) == pytest.approx(hand)


def test_mope_mixed_loss_is_the_mse_of_the_mixed_action_by_hand():
    batch, output = _mope_batch()
    # Mixed actions: [0.55, -0.375] and [0.1, 0.4].
    hand = ((0.05**2 + 0.125**2) + (0.1**2 + 0.6**2)) / 2
    loss = make_method("mope", loss="mixed", schedule="joint").loss(batch, output, None)["loss_bc"]
    assert float(loss) == pytest.approx(hand)
    assert float(make_method("finetune").loss(batch, output, None)["loss_bc"]) == pytest.approx(hand)


def test_mope_split_losses_by_hand():
    """split: the newest column's own error on the current task's rows (loss_bc), and eq. 13 on the
    detached experts for the gate (loss_gate): no gradient of the gate loss reaches the experts."""
    batch, output = _mope_batch()
    batch.set("task_id", torch.tensor([1, 0]))  # row 0 is the current task's, row 1 history
    experts = output["expert_actions"].clone().requires_grad_(True)
    weights = output["gate_weights"].clone().requires_grad_(True)
    output.set("expert_actions", experts)
    output.set("gate_weights", weights)
    method = make_method("mope", schedule="split", loss="weighted")
    method._task = 1
    losses = method.loss(batch, output, None)
    # newest expert on row 0: (1.0 - 0.5)² + (0.0 + 0.5)²; row 1 is history and does not count
    assert float(losses["loss_bc"].detach()) == pytest.approx(0.5)
    hand_gate = ((0.75 * 0.01 + 0.25 * 0.5) + (0.5 * 1.0 + 0.5 * 0.08)) / 2
    assert float(losses["loss_gate"].detach()) == pytest.approx(hand_gate)
    g_experts, g_weights = torch.autograd.grad(losses["loss_gate"], [experts, weights], allow_unused=True)
    assert g_experts is None and g_weights is not None


def test_mope_task_gate_loss_is_the_cross_entropy_against_each_rows_own_task_expert():
    batch, output = _mope_batch()  # gate weights [[0.75, 0.25], [0.5, 0.5]]
    batch.set("task_id", torch.tensor([0, 1]))
    method = make_method("mope", schedule="split", loss="task")
    method._task = 1
    hand = -(math.log(0.75) + math.log(0.5)) / 2
    assert float(method.loss(batch, output, None)["loss_gate"].detach()) == pytest.approx(hand)
    # a row of a later task than there are experts (cannot happen in the loop) goes to the newest
    batch.set("task_id", torch.tensor([5, 5]))
    assert float(method.loss(batch, output, None)["loss_gate"].detach()) == pytest.approx(-(math.log(0.25) + math.log(0.5)) / 2)
    with pytest.raises(ConfigError, match="method.loss"):
        make_method("mope", schedule="joint", loss="task")


def test_kl_imitation_losses():
    batch = TensorDict(
        {"action_loc": torch.tensor([[0.2, -0.1]]), "action_scale": torch.tensor([[0.5, 0.1]])}, [1]
    )
    action = torch.tensor([[0.3, 0.1]])
    expert = torch.distributions.Normal(batch["action_loc"], batch["action_scale"])
    # Deterministic policy: Gaussian NLL of its action under the expert's distribution,
    # before the tanh (the dataset's convention) or as given.
    nll_pre = -expert.log_prob(torch.atanh(action)).sum(-1)
    torch.testing.assert_close(imitation_error(action, batch, "kl"), nll_pre)
    nll = -expert.log_prob(action).sum(-1)
    torch.testing.assert_close(imitation_error(action, batch, "kl", pre_tanh=False), nll)
    # Gaussian policy: KL(expert || policy), with the policy's loc = atanh(action) pre-tanh.
    scale = torch.tensor([[0.4, 0.2]])
    policy = torch.distributions.Normal(torch.atanh(action), scale)
    kl = torch.distributions.kl_divergence(expert, policy).sum(-1)
    torch.testing.assert_close(imitation_error(action, batch, "kl", scale=scale), kl)
    # Per-expert actions [B, M, A] broadcast against [B, A] targets.
    per_expert = imitation_error(torch.stack([action, -action], 1), batch, "kl")
    assert per_expert.shape == (1, 2)
    torch.testing.assert_close(per_expert[:, 0], nll_pre)
    with pytest.raises(ConfigError, match="method.imitation"):
        imitation_error(action, batch, "l1")
    with pytest.raises(ConfigError, match="method.imitation"):
        make_method("finetune", imitation="l1")


def test_kl_imitation_trains_a_policy_toward_the_expert_mean():
    torch.manual_seed(0)
    obs = torch.randn(128, OBS)
    loc = 0.5 * obs[:, :ACT]
    data = TensorDict(
        {"observation": obs, "action": torch.tanh(loc), "action_loc": loc, "action_scale": torch.full_like(loc, 0.3)},
        [128],
    )
    policy = make_policy("mlp", OBS, ACT, hidden_sizes=[32])
    method = make_method("finetune", imitation="kl")
    fit_task(policy, method, make_task_buffer(data, seed=0), steps=300, batch_size=32, lr=3e-3)
    with torch.no_grad():
        err = (policy(data.select("observation"))["action"] - data["action"]).pow(2).sum(-1).mean()
    assert float(err) < 0.05


def test_gate_entropy_penalty():
    uniform = torch.full((4, 3), 1 / 3)
    assert torch.allclose(gate_entropy(uniform), torch.full((4,), math.log(3)))
    assert float(gate_entropy(torch.tensor([[1.0, 0.0]]))[0]) == pytest.approx(0.0, abs=1e-9)
    _, output = _mope_batch()
    extra = make_method("mope", entropy_weight=0.5).extra_losses(None, None, output)
    assert float(extra["loss_gate_entropy"]) == pytest.approx(0.5 * float(gate_entropy(output["gate_weights"]).mean()))
    assert make_method("mope").extra_losses(None, None, output) == {}


def test_forward_leaves_the_batch_untouched():
    policy = make_policy("mlp", OBS, ACT, hidden_sizes=[8])
    batch = _buffer().sample(5)
    target = batch["action"].clone()
    out = forward(policy, batch)
    assert torch.equal(batch["action"], target) and not torch.equal(out["action"], target)


# --- EWC ---------------------------------------------------------------------------------------


def test_diagonal_fisher_matches_per_sample_autograd():
    torch.manual_seed(0)
    net = make_policy("mlp", OBS, ACT, hidden_sizes=[5, 4]).module
    obs = torch.randn(12, OBS)
    params = dict(net.named_parameters())
    fisher = diagonal_fisher(net, obs, params, sigma=0.5, max_chunk_elements=200)  # several chunks
    brute = {k: torch.zeros_like(p) for k, p in params.items()}
    for i in range(len(obs)):
        for d in range(ACT):
            net.zero_grad()
            net(obs[i : i + 1])[0, d].backward()
            for k, p in params.items():
                brute[k] += p.grad.pow(2)
    for k in params:
        torch.testing.assert_close(fisher[k], brute[k] / (len(obs) * 0.25))
        assert not fisher[k].requires_grad


def test_ewc_penalty_is_zero_on_task0_and_positive_after():
    torch.manual_seed(0)
    policy = make_policy("mlp", OBS, ACT, hidden_sizes=[16])
    ewc = make_method("ewc", ewc_lambda=10.0, fisher_samples=32)
    buffers = [_buffer(shift=s, seed=int(s)) for s in (0.0, 2.0)]
    fit_task(policy, ewc, buffers[0], steps=10, batch_size=16, lr=1e-2)
    assert float(ewc.extra_losses(None, policy, None)["loss_ewc"]) == 0.0
    ewc.after_task(0, policy, buffers[0])
    assert float(ewc.extra_losses(None, policy, None)["loss_ewc"].detach()) == 0.0  # still at the anchor
    stats = fit_task(policy, ewc, buffers[1], steps=10, batch_size=16, lr=1e-2)
    assert stats["loss_ewc"] > 0 and float(ewc.extra_losses(None, policy, None)["loss_ewc"].detach()) > 0
    ewc.after_task(1, policy, buffers[1])
    assert len(ewc.consolidated) == 2
    online = make_method("ewc", mode="online", gamma=0.5, fisher_samples=32)
    online.after_task(0, policy, buffers[0])
    first = {k: v.clone() for k, v in online.consolidated[0][0].items()}
    online.after_task(1, policy, buffers[1])
    assert len(online.consolidated) == 1
    k = next(iter(first))
    assert torch.all(online.consolidated[0][0][k] >= 0.5 * first[k] - 1e-12)


# --- OWL ---------------------------------------------------------------------------------------


def test_exp_weights_bandit_finds_the_best_arm():
    rng = np.random.default_rng(0)
    bandit = ExpWeights(3, lr=1.0, decay=0.9, epsilon=0.1, seed=0)
    for _ in range(150):
        bandit.update((1.0 if bandit.arm == 2 else 0.0) + 0.1 * rng.standard_normal())
        bandit.sample()
    assert bandit.probabilities.argmax() == 2
    assert np.mean(np.array(bandit.choices[-50:]) == 2) > 0.7


def test_owl_picks_the_head_whose_returns_are_best_without_a_task_label():
    torch.manual_seed(0)
    policy = make_policy("owl", OBS, ACT, hidden_sizes=[8])
    owl = make_method("owl", seed=0)
    for task in range(3):
        policy = owl.before_task(task, policy)
        assert policy.num_heads == task + 1 and policy.head == task
    goal = policy.module.all_heads(torch.zeros(1, OBS))[0, 1].detach()  # head 1 drives best
    owl.begin_eval(policy)
    td = TensorDict({"observation": torch.zeros(OBS)}, [])
    for _ in range(150):
        action = owl.act(policy, td.copy())["action"]
        owl.observe_episode(-float((action - goal).norm()))  # the episode's return
    assert owl.bandit.probabilities.argmax() == 1
    assert np.mean(np.array(owl.bandit.choices[-50:]) == 1) > 0.7


def test_owl_concurrent_episodes_each_use_their_own_head():
    torch.manual_seed(0)
    policy = make_policy("owl", OBS, ACT, hidden_sizes=[8])
    owl = make_method("owl", seed=0, bandit_epsilon=1.0)  # uniform draws
    for task in range(3):
        owl.before_task(task, policy)
    owl.begin_eval(policy)
    for slot in range(4):
        owl.begin_episode(slot)
    while len(set(owl._arms.values())) < 2:  # make sure the batch mixes heads
        owl.begin_episode(3)
    obs = torch.randn(4, OBS)
    out = owl.act(policy, TensorDict({"observation": obs}, [4]), slots=[0, 1, 2, 3])
    every = policy.module.all_heads(obs)
    for row, slot in enumerate(range(4)):
        torch.testing.assert_close(out["action"][row], every[row, owl._arms[slot]])
    owl.observe_episode(1.0, slot=2)
    assert 2 not in owl._arms and len(owl.bandit.feedback) == 1
    with pytest.raises(ConfigError, match="slot 2"):
        owl.observe_episode(1.0, slot=2)


def test_owl_regularises_only_the_trunk():
    policy = make_policy("owl", OBS, ACT, hidden_sizes=[8, 8])
    owl = make_method("owl", fisher_samples=16)
    owl.before_task(0, policy)
    owl.after_task(0, policy, _buffer())
    names = set(owl.consolidated[0][0])
    assert names and all(k.startswith("trunk.") for k in names)
    with pytest.raises(ConfigError, match="multi-head"):
        owl.before_task(1, make_policy("mlp", OBS, ACT))


# --- growing methods, registry, Γ ---------------------------------------------------------------


@pytest.mark.parametrize("name", ["mope", "pen"])
def test_growing_methods_add_an_expert_per_task_and_freeze(name):
    policy = make_policy(name, OBS, ACT, hidden_sizes=[8])
    method = make_method(name)
    for task in range(3):
        policy = method.before_task(task, policy)
        assert policy.num_experts == task + 1 and policy.module.columns.num_frozen == task
        method.after_task(task, policy, _buffer())
        assert policy.module.columns.num_frozen == task + 1
    with pytest.raises(ConfigError, match="policy"):
        method.before_task(1, make_policy("mlp", OBS, ACT))


def test_mope_least_squares_option_fits_the_new_expert():
    torch.manual_seed(0)
    policy = make_policy("mope", OBS, ACT, hidden_sizes=[32])
    method = make_method("mope", least_squares=True, least_squares_samples=256)
    buffer = _buffer(256)
    source = method.train_data(0, buffer, None)
    batch = buffer.sample(256)
    with torch.no_grad():
        before = float(method.imitation_error(forward(policy, batch)["action"], batch).mean())
        method.after_task(0, policy, buffer)
        after = float(method.imitation_error(forward(policy, batch)["action"], batch).mean())
    assert source is method._source and after < 0.5 * before


def test_joint_trains_on_every_task_so_far():
    joint = make_method("joint", seed=0)
    buffers = [_buffer(seed=s) for s in range(3)]
    for task, buffer in enumerate(buffers):
        source = joint.train_data(task, buffer, None)
    assert isinstance(source, UnionSource) and source.sources == buffers


def test_every_method_config_composes_and_instantiates_its_class():
    classes = method_classes()
    assert set(classes) == {"finetune", "joint", "er", "ewc", "owl", "pen", "mope"}
    with pytest.raises(ConfigError, match="method.name"):
        make_method("lwf")
    with pytest.raises(ConfigError, match="method.loss"):
        make_method("mope", loss="l1")
    for name, cls in classes.items():
        cfg = compose([f"method={name}", "seed=7"])
        # the loop's call (mope.stream_state.make_method): _target_ is the class itself
        method = instantiate(cfg.method, policy=cfg.policy.name)
        assert type(method) is cls and isinstance(method, Method)
        assert cfg.method._target_ == f"{cls.__module__}.{cls.__qualname__}"
        assert method.name == name and repr(method).startswith(f"{cls.__name__}(name={name!r}")
        # the shared entry (conf/method/common/imitation.yaml) reached every method
        assert (method.imitation, method.target_key, method.seed) == ("mse", "action", 7)
        # the method's config picks its network through the defaults list
        assert cfg.policy.name == method.policy_name == cls.default_policy
        policy = instantiate(cfg.policy)(obs_dim=OBS, action_dim=ACT)
        method.before_task(0, policy)


def test_train_until_within_tolerance_stops_at_gamma_or_the_cap():
    deltas = iter([1.0, 0.5, 0.2, 0.05, 0.01])
    trained = []
    extra, delta = train_until_within_tolerance(trained.append, lambda: next(deltas), 0.1, 1000, 10)
    assert (extra, delta, trained) == (30, 0.05, [10, 10, 10])
    extra, delta = train_until_within_tolerance(trained.append, lambda: 1.0, 0.1, 25, 10)
    assert (extra, trained[-3:]) == (25, [10, 10, 5])
    extra, _ = train_until_within_tolerance(trained.append, lambda: 0.0, 0.1, 25, 10)
    assert extra == 0


def test_fit_task_applies_the_tolerance_and_logs():
    torch.manual_seed(0)
    policy = make_policy("mope", OBS, ACT, hidden_sizes=[16])
    method = make_method("mope", tolerance=1e-9, tolerance_max_steps=20, tolerance_check_every=10)
    logged = []
    stats = fit_task(policy, method, _buffer(), steps=10, batch_size=8, lr=1e-3, log_every=5,
                     log_fn=lambda step, values: logged.append((step, values)))
    assert stats["extra_steps"] == 20 and stats["output_difference"] > 1e-9
    assert [s for s, _ in logged] == [5, 10, 15, 20, 25, 30] and "train/loss_bc" in logged[0][1]
    assert stats["samples_per_s"] > 0


# --- a toy continual stream with a known answer ---------------------------------------------------

TOY_OBS = 259


def _toy_stream(seed: int = 0, n_train: int = 512, n_test: int = 256):
    """3 tasks: inputs from distinct clusters, targets tanh(offset_k + A_k (x − μ_k)) per task."""
    return cluster_stream(seed, n_train, n_test, obs_dim=TOY_OBS, action_dim=ACT)


def _run_stream(name: str, policy_name: str, seed: int = 0, **cfg) -> np.ndarray:
    """Success matrix R[t, j]: share of test samples of task j with squared error < 0.2 after task t."""
    torch.manual_seed(seed)
    train, test = _toy_stream(seed)
    policy = make_policy(policy_name, TOY_OBS, ACT, hidden_sizes=[64, 64])
    method = make_method(name, **cfg)
    replay = ContinualReplay(history_size=256, seed=seed)
    R = np.zeros((3, 3))
    for t in range(3):
        current = replay.task_buffer(t, train[t])
        policy = method.before_task(t, policy)
        fit_task(policy, method, method.train_data(t, current, replay.history), steps=200, batch_size=64, lr=1e-3)
        method.after_task(t, policy, current)
        replay.add_to_history(t)
        with torch.no_grad():
            for j in range(3):
                err = (forward(policy, test[j])["action"] - test[j]["action"]).pow(2).sum(-1)
                R[t, j] = float((err < 0.2).float().mean())
    return R


@pytest.fixture(scope="module")
def finetune_matrix():
    return _run_stream("finetune", "mlp")


def test_toy_stream_finetune_learns_each_task_then_forgets(finetune_matrix):
    R = finetune_matrix
    assert np.diag(R).min() > 0.85  # every task is learnt when it is trained
    assert metrics.forgetting(R) > 0.2


@pytest.mark.parametrize(
    "name, policy_name, cfg, max_forgetting",
    [
        ("er", "mlp", {"seed": 0}, 0.1),
        # Diagonal EWC is the weakest here (0.06 at this seed, 0.0–0.15 over seeds 0–3).
        ("ewc", "mlp", {"ewc_lambda": 100.0}, 0.15),
        ("mope", "mope", {"seed": 0}, 0.1),
    ],
)
def test_toy_stream_methods_forget_less_than_finetune(finetune_matrix, name, policy_name, cfg, max_forgetting):
    R = _run_stream(name, policy_name, **cfg)
    assert np.diag(R).min() > 0.85
    assert metrics.forgetting(R) < max_forgetting
    assert metrics.forgetting(R) < 0.5 * metrics.forgetting(finetune_matrix)
    assert metrics.final_success(R) > metrics.final_success(finetune_matrix) + 0.1


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_smoke_growing_policy_replay_and_ewc_on_cuda():
    """Smoke test: growth, reservoir replay, EWC and eq. 14 keep every tensor on the GPU."""
    replay = ContinualReplay(history_size=32, seed=0, device="cuda")
    for name in ("mope", "ewc", "owl"):
        method = make_method(name, **({"least_squares": True, "least_squares_samples": 64} if name == "mope" else {}))
        policy = make_policy(method.policy_name, OBS, ACT, hidden_sizes=[8]).to("cuda")
        for task in range(2):
            data = _buffer(seed=task).sample(64)
            current = replay.task_buffer(task, data.exclude("index"))
            policy = method.before_task(task, policy)
            fit_task(policy, method, method.train_data(task, current, replay.history), 3, 8, 1e-3)
            method.after_task(task, policy, current)
            replay.add_to_history(task)
        assert all(p.is_cuda for p in policy.parameters())
        out = method.act(policy, TensorDict({"observation": torch.rand(2, OBS, device="cuda")}, [2]))
        assert out["action"].is_cuda


# --- MoPE's gate: entropy sign, routing, the shared history share -------------------------------


@pytest.mark.parametrize("beta", [0.5, -0.5])
def test_gate_entropy_term_moves_entropy_in_the_sign_of_its_weight(beta):
    """Only the entropy term trains (the gate's eq. 13 term is zero with equal experts)."""
    torch.manual_seed(0)
    policy = make_policy("mope", OBS, ACT, hidden_sizes=[8], num_experts=3)
    net = policy.module
    with torch.no_grad():
        net.gate.linear.weight.normal_(0, 0.3)  # start away from both extremes
    net.freeze()
    data = _buffer(256)
    method = make_method("mope", entropy_weight=beta, schedule="split", loss="weighted")
    method._task = 2
    with torch.no_grad():
        before = float(gate_entropy(forward(policy, data.sample(256))["gate_weights"]).mean())
    out = forward(policy, data.sample(8))
    assert torch.allclose(out["gate_weights"].sum(-1), torch.ones(8))
    fit_task(policy, method, data, steps=100, batch_size=64, lr=1e-2)
    with torch.no_grad():
        after = float(gate_entropy(forward(policy, data.sample(256))["gate_weights"]).mean())
    assert (after - before) * beta < 0, (before, after)
    assert abs(after - before) > 0.05


def _routing_stream(seed: int = 0, n_train: int = 2000, n_test: int = 300, obs: int = 32):
    """Three tasks on distinct input clusters (the input identifies the task), each with its own
    nonlinear target; the reservoir keeps ~10 % of the history, so the newest column cannot
    learn old tasks as well as the column trained on them."""
    return cluster_stream(seed, n_train, n_test, obs_dim=obs, action_dim=ACT, mu_scale=0.5, spread=0.2, gain=6.0)


def _routing_run(method_cfg: dict, seed: int = 0, policy_overrides: tuple = ()):
    """Success matrix (squared error < 0.01) and the argmax expert's share per scenario after the last task."""
    torch.manual_seed(seed)
    train, test = _routing_stream(seed)
    cfg = compose(["method=mope", f"seed={seed}", *policy_overrides])
    policy = instantiate(cfg.policy)(obs_dim=32, action_dim=ACT, hidden_sizes=[32, 32])  # the default MoPE network
    method = instantiate(cfg.method, policy="mope", **method_cfg)
    replay = ContinualReplay(history_size=200, seed=seed)
    R = np.zeros((3, 3))
    for t in range(3):
        current = replay.task_buffer(t, train[t])
        policy = method.before_task(t, policy)
        fit_task(policy, method, method.train_data(t, current, replay.history if t else None), steps=600,
                 batch_size=128, lr=1e-3)
        method.after_task(t, policy, current)
        replay.add_to_history(t)
        policy.eval()  # acting: policy.routing applies (top1 by default)
        with torch.no_grad():
            for j in range(3):
                out = forward(policy, test[j])
                R[t, j] = float(((out["action"] - test[j]["action"]).pow(2).sum(-1) < 0.01).float().mean())
        policy.train()
    with torch.no_grad():
        argmax = [forward(policy, test[j])["gate_weights"].argmax(-1) for j in range(3)]
    routing = [float((a >= j).float().mean()) for j, a in enumerate(argmax)]  # the report's routing accuracy
    own = [float((a == j).float().mean()) for j, a in enumerate(argmax)]  # the expert of the task itself
    return R, routing, own


@pytest.fixture(scope="module")
def routing_default():
    return _routing_run({})


def test_mope_default_gate_routes_each_task_to_its_own_expert(routing_default):
    R, routing, own = routing_default
    assert min(routing) >= 0.9 and min(own) >= 0.9, (routing, own)
    assert np.diag(R).min() > 0.6, R  # each task learnt (an untrained policy scores 0)


def test_mope_top1_routing_forgets_nothing():
    """Frozen experts and a gate that routes, acting with the top expert alone: nothing learnt is
    forgotten (the default soft mixture blends in the wrong expert where the gate is unsure)."""
    R, routing, own = _routing_run({}, policy_overrides=("policy.routing=top1",))
    assert min(own) >= 0.9, own
    assert metrics.forgetting(R) < 0.05, R
    assert np.diag(R).min() > 0.6, R


def test_mope_joint_schedule_collapses_onto_the_newest_expert(routing_default):
    """The first implementation (one loss through gate and column) sends task 0's states to a later
    expert that learnt task 0 only from the replay, and forgets it: the test above can fail."""
    R, routing, own = _routing_run({"schedule": "joint", "loss": "weighted", "history_ratio": None, "gate_balance": False},
                                   policy_overrides=("policy.gate_hidden=[]", "policy.routing=soft",
                                                     "policy.gate_structure=softmax", "policy.route_threshold=null"))
    assert own[0] < 0.6, own
    assert R[-1, 0] < R[0, 0] - 0.5, R  # task 0 forgotten (0.92 -> 0.15 at this seed)
    assert routing_default[2][0] >= 0.9  # while the default gate keeps task 0 on its own expert


@pytest.mark.parametrize("method_name", ["er", "pen", "mope"])
def test_history_share_key_gives_that_share_of_every_batch(method_name):
    cfg = compose([f"method={method_name}", "replay.history_share=0.25"])
    method = instantiate(cfg.method, policy=cfg.policy.name)
    replay = instantiate(cfg.replay)
    for t in range(2):
        replay.task_buffer(t, TensorDict({"observation": torch.randn(400, OBS), "action": torch.rand(400, ACT)}, [400]))
    replay.add_to_history(0)
    source = method.train_data(1, replay.tasks[1], replay.history)
    shares = [float((source.sample(64)["task_id"] == 0).float().mean()) for _ in range(20)]
    assert all(s == pytest.approx(0.25) for s in shares), shares
    assert compose([f"method={method_name}"]).method.history_ratio == compose([]).replay.history_share


def test_owl_oracle_head_selection_drives_each_scenario_with_its_own_head():
    policy = make_policy("owl", OBS, ACT, hidden_sizes=[8])
    method = make_method("owl", head_selection="oracle", seed=0)
    for t in range(3):
        policy = method.before_task(t, policy)
    obs = TensorDict({"observation": torch.randn(4, OBS)}, [4])
    every = policy.module.all_heads(obs["observation"])
    for task in (0, 1, 2, None):
        method.begin_eval(policy, task_hint=task)
        for slot in range(4):
            method.begin_episode(slot)
        action = method.act(policy, obs.clone(), slots=[0, 1, 2, 3])["action"]
        torch.testing.assert_close(action, every[:, 2 if task is None else task])
    with pytest.raises(ConfigError, match="head_selection"):
        make_method("owl", head_selection="psychic")


def test_joint_from_scratch_reinitialises_before_each_task_and_trains_on_the_union():
    for from_scratch in (True, False):
        policy = make_policy("mlp", OBS, ACT, hidden_sizes=[16])
        method = make_method("joint", from_scratch=from_scratch, seed=0)
        replay = ContinualReplay(history_size=32, seed=0)
        after_task0 = None
        for t in range(2):
            torch.manual_seed(100 + t)
            policy = method.before_task(t, policy)
            if t == 1:  # from scratch: the weights after task 0 are gone before task 1 trains
                same = all(torch.equal(a, b) for a, b in zip(policy.parameters(), after_task0))
                assert same is not from_scratch
            current = replay.task_buffer(t, _buffer(64, shift=float(t), seed=t).sample(64).exclude("index"))
            source = method.train_data(t, current, replay.history)
            fit_task(policy, method, source, steps=20, batch_size=16, lr=1e-3)
            after_task0 = after_task0 or [p.detach().clone() for p in policy.parameters()]
            replay.add_to_history(t)
        assert isinstance(source, UnionSource) and len(source.sources) == 2


def test_mope_classify_gate_loss_targets_the_earliest_expert_within_the_margin():
    """classify: −log w of each row's lowest-error expert; with a margin, ties go to the older one."""
    batch, output = _mope_batch()
    # per-expert errors: row 0: 0.01 (expert 0) vs 0.5 (expert 1); row 1: 1.0 vs 0.08
    method = make_method("mope", schedule="split", loss="classify")
    method._task = 1
    w = output["gate_weights"]
    hand = -(torch.log(w[0, 0]) + torch.log(w[1, 1])) / 2
    assert float(method._gate_loss(batch, output, None)) == pytest.approx(float(hand))
    lenient = make_method("mope", schedule="split", loss="classify", gate_margin=1.0)
    hand = -(torch.log(w[0, 0]) + torch.log(w[1, 0])) / 2  # within 1.0 of the best: the older expert
    assert float(lenient._gate_loss(batch, output, None)) == pytest.approx(float(hand))
    with pytest.raises(ConfigError, match="method.loss"):
        make_method("mope", schedule="joint", loss="classify").loss(batch, output, None)


def test_gate_with_hidden_layers_grows_only_its_softmax_layer():
    policy = make_policy("mope", OBS, ACT, hidden_sizes=[8], gate_hidden=[16])
    net = policy.module
    body = [p.detach().clone() for p in net.gate.body.parameters()]
    net.add_expert()
    assert net.gate.linear.in_features == 16 and net.gate.linear.out_features == 2
    assert all(torch.equal(a, b) for a, b in zip(body, net.gate.body.parameters()))
    out = policy(TensorDict({"observation": torch.randn(5, OBS)}, [5]))
    assert torch.allclose(out["gate_weights"].sum(-1), torch.ones(5))
    with pytest.raises(ConfigError, match="gate_hidden"):
        make_policy("mope", OBS, ACT, gate_input="actions", gate_hidden=[16])


def test_mope_gate_balance_weighs_every_task_in_the_batch_equally():
    batch, output = _mope_batch()  # gate weights [[0.75, 0.25], [0.5, 0.5]]
    batch = torch.cat([batch, batch[1:], batch[1:]])  # rows: task 0 once, task 1 three times
    output = torch.cat([output, output[1:], output[1:]])
    batch.set("task_id", torch.tensor([0, 1, 1, 1]))
    plain = make_method("mope", schedule="split", loss="task", gate_balance=False)
    balanced = make_method("mope", schedule="split", loss="task", gate_balance=True)
    plain._task = balanced._task = 1
    row0, row1 = -math.log(0.75), -math.log(0.5)
    assert float(plain.loss(batch, output, None)["loss_gate"].detach()) == pytest.approx((row0 + 3 * row1) / 4)
    assert float(balanced.loss(batch, output, None)["loss_gate"].detach()) == pytest.approx((row0 + row1) / 2)


def _gate_split_after_tasks(structure: str, seed: int = 0):
    """Trains MoPE (default method) on three overlapping tasks and returns, on every task's states,
    how the gate splits expert 0 against expert 1 (ω₀ / (ω₀ + ω₁)) after task 1 and after task 2."""
    torch.manual_seed(seed)
    policy = make_policy("mope", OBS, ACT, hidden_sizes=[16], gate_hidden=[16], gate_structure=structure)
    method = make_method("mope")
    replay = ContinualReplay(history_size=256, seed=seed)
    probe = torch.cat([_buffer(128, shift=0.5 * t, seed=10 + t).sample(128)["observation"] for t in range(3)])
    splits = []
    for t in range(3):
        current = replay.task_buffer(t, _buffer(512, shift=0.5 * t, seed=t).sample(512))
        policy = method.before_task(t, policy)
        fit_task(policy, method, method.train_data(t, current, replay.history if t else None), steps=150,
                 batch_size=64, lr=1e-2)
        method.after_task(t, policy, current)
        replay.add_to_history(t)
        if t:
            with torch.no_grad():
                w = forward(policy, TensorDict({"observation": probe}, [len(probe)]))["gate_weights"]
            splits.append(w[:, 0] / (w[:, 0] + w[:, 1]))
    return splits


def test_cascade_gate_weights_are_the_chain_of_its_binary_decisions_and_sum_to_one():
    net = make_policy("mope", OBS, ACT, hidden_sizes=[8], gate_hidden=[16], gate_structure="cascade").module
    x = torch.randn(7, OBS)
    assert torch.equal(net(x)[1], torch.ones(7, 1))  # one expert: no decision to make
    net.add_expert()
    assert torch.allclose(net(x)[1], torch.full((7, 2), 0.5))  # the new decision starts at its prior, 1/2
    with torch.no_grad():
        net.gate.discriminators[0][-1].weight.normal_()
    net.add_expert()
    d1, d2 = (torch.sigmoid(d(x)) for d in net.gate.discriminators)
    w = net(x)[1]
    torch.testing.assert_close(w, torch.cat([(1 - d1) * (1 - d2), d1 * (1 - d2), d2], -1))
    torch.testing.assert_close(w.sum(-1), torch.ones(7))
    assert torch.allclose(d2, torch.full_like(d2, 1 / 3))  # the prior of the third expert, 1/M
    assert [p.requires_grad for p in net.gate.discriminators[0].parameters()] == [False] * 4
    assert all(p.requires_grad for p in net.gate.discriminators[1].parameters())
    with pytest.raises(ConfigError, match="gate_input"):
        make_policy("mope", OBS, ACT, gate_input="actions", gate_hidden=[], gate_structure="cascade")


def test_route_threshold_acts_with_the_newest_expert_whose_decision_reaches_it():
    """policy.route_threshold: top1 picks the newest k with d_k >= threshold (expert 0 when none),
    which differs from the largest chain weight; it is refused off the cascade or off top1."""
    net = make_policy("mope", OBS, ACT, hidden_sizes=[8], gate_hidden=[16], gate_structure="cascade",
                      routing="top1", route_threshold=0.3).module
    net.add_expert(), net.add_expert()
    x = torch.randn(64, OBS)
    with torch.no_grad():
        for d in net.gate.discriminators:
            d[-1].weight.normal_(std=3.0)
    net.eval()
    d = net.gate.decisions(x)
    torch.testing.assert_close(d, torch.cat([torch.sigmoid(k(x)) for k in net.gate.discriminators], -1))
    want = torch.where(d[:, 1] >= 0.3, 2, torch.where(d[:, 0] >= 0.3, 1, 0))
    _, weights, _, _ = net(x)
    assert torch.equal(weights.argmax(-1), want) and torch.equal(weights.sum(-1), torch.ones(64))
    assert len(set(want.tolist())) == 3  # all three cases occur
    net.route_threshold = None
    chain = net.gate(x, None)
    assert torch.equal(net(x)[1].argmax(-1), chain.argmax(-1))
    assert not torch.equal(chain.argmax(-1), want)  # the threshold changes which expert acts
    net.train()
    torch.testing.assert_close(net(x)[1], chain)  # training keeps the soft chain weights
    for kwargs in ({"gate_structure": "softmax", "routing": "top1"}, {"gate_structure": "cascade", "routing": "soft"}):
        with pytest.raises(ConfigError, match="route_threshold"):
            make_policy("mope", OBS, ACT, gate_hidden=[16], route_threshold=0.3, **kwargs)
    with pytest.raises(ConfigError, match="strictly between 0 and 1"):
        make_policy("mope", OBS, ACT, gate_hidden=[16], gate_structure="cascade", routing="top1", route_threshold=1.0)


def test_later_policy_keys_at_their_earlier_value_leave_the_identity_unchanged():
    """Folders written before policy.gate_structure / policy.route_threshold existed still resume."""
    from mope.config import compose
    from mope.results import learner_identity

    softmax = learner_identity(compose(["method=mope", "policy.gate_structure=softmax",
                                        "policy.route_threshold=null"]))["policy"]
    assert "gate_structure" not in softmax and "route_threshold" not in softmax
    argmax = learner_identity(compose(["method=mope", "policy.route_threshold=null"]))["policy"]
    assert argmax["gate_structure"] == "cascade" and "route_threshold" not in argmax  # session 12-13 cascade runs
    cascade = learner_identity(compose(["method=mope"]))["policy"]  # the default since session 14
    assert cascade["gate_structure"] == "cascade" and cascade["route_threshold"] == 0.2


def test_cascade_gate_keeps_how_older_experts_split_a_state_while_the_softmax_gate_moves_it():
    """A later task can take states away from the older experts but, with the cascade, cannot move a
    state from one older expert to another; the flat softmax gate retrains the old logits."""
    before, after = _gate_split_after_tasks("cascade")
    torch.testing.assert_close(after, before)
    assert float(before.std()) > 0.05  # the split is not a constant: task 1's decision was learnt
    before, after = _gate_split_after_tasks("softmax")
    assert float((after - before).abs().max()) > 0.05
