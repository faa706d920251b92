"""Mixture of Progressive Experts: progressive columns mixed by a softmax gate (eqs. 10–12, 14).

The gate reads the observation (``state``, the paper's X_t), the concatenated expert actions
(``actions``, the authors' released code) or ``both``; it grows one output (and, when it reads
actions, ``action_dim`` inputs) per added expert, keeping the old rows.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn

from mope.config import check_choice, require
from mope.modules.progressive import PENNet
from mope.modules.squash import squash_derivative

GATE_INPUTS = ("state", "actions", "both")
#: Where the squash sits relative to the mixture (see :class:`MoPENet`).
MIXES = ("squashed", "raw")
#: How the gate's weights act at test time: ``soft`` (the convex mixture, eq. 12) or ``top1``.
ROUTINGS = ("soft", "top1")
#: How the gate is built (see :class:`Gate` and :class:`CascadeGate`).
GATE_STRUCTURES = ("softmax", "cascade")


def _state_body(obs_dim: int, hidden_sizes: Sequence[int]) -> tuple[nn.Sequential, int]:
    """ReLU layers on the state; returns them and their output width."""
    layers: list[nn.Module] = []
    width = obs_dim
    for h in hidden_sizes:
        layers += [nn.Linear(width, int(h)), nn.ReLU()]
        width = int(h)
    return nn.Sequential(*layers), width


def _checked_prior(new_expert_prior: float | None) -> float | None:
    """``policy.new_expert_prior``: null or a probability in (0, 1)."""
    require(new_expert_prior is None or 0.0 < new_expert_prior < 1.0, "policy.new_expert_prior",
            f"must be null or in (0, 1), got {new_expert_prior}")
    return new_expert_prior


class Gate(nn.Module):
    """One linear layer and a softmax over experts (eq. 11).

    Args:
        obs_dim: observation size.
        action_dim: action size.
        num_experts: outputs now.
        gate_input: ``state`` | ``actions`` | ``both``.
        new_expert_prior: the gate probability an added expert starts with (on the bias part of
            the logits); ``None`` gives it an equal share, ``1 / num_experts``.
        hidden_sizes: ReLU layers on the state before the softmax layer (``()``: linear, eq. 11);
            only the softmax layer grows with the experts.
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        num_experts: int = 1,
        gate_input: str = "state",
        new_expert_prior: float | None = None,
        hidden_sizes: Sequence[int] = (),
    ) -> None:
        super().__init__()
        self.gate_input = check_choice(gate_input, GATE_INPUTS, "policy.gate_input")
        hidden = [int(h) for h in hidden_sizes]
        require(not hidden or self.gate_input == "state", "policy.gate_hidden",
                "a gate with hidden layers reads the state only: set policy.gate_input=state")
        #: State features the gate's last (growing) layer reads: empty for the paper's linear gate.
        self.body, self.feature_dim = _state_body(obs_dim, hidden)
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.new_expert_prior = _checked_prior(new_expert_prior)
        self.linear = nn.Linear(self._in_features(num_experts), num_experts)
        # One expert: its weight is always 1, so the logits start at 0 rather than at random.
        nn.init.zeros_(self.linear.weight)
        nn.init.zeros_(self.linear.bias)

    def _in_features(self, num_experts: int) -> int:
        reads_state = self.gate_input in ("state", "both")
        reads_actions = self.gate_input in ("actions", "both")
        return self.feature_dim * reads_state + self.action_dim * num_experts * reads_actions

    @property
    def num_experts(self) -> int:
        return self.linear.out_features

    def reset(self) -> None:
        """Re-initialises the gate for a new task (the authors' code builds a new gate per task):
        zero weights; equal biases for the old experts and ``new_expert_prior`` of the bias-only
        softmax mass for the newest (an equal share when it is ``None``)."""
        with torch.no_grad():
            self.linear.weight.zero_()
            self.linear.bias.zero_()
            n = self.num_experts
            if n > 1 and self.new_expert_prior is not None:
                p = self.new_expert_prior
                self.linear.bias[-1] = math.log(n - 1) + math.log(p / (1.0 - p))

    def add_expert(self) -> None:
        """Adds one output; old rows are kept, the new row has zero weights and a bias that
        gives the new expert ``new_expert_prior`` of the bias-only softmax mass."""
        old = self.linear
        n = old.out_features + 1
        new = nn.Linear(self._in_features(n), n).to(old.weight.device, old.weight.dtype)
        with torch.no_grad():
            new.weight.zero_()
            if self.gate_input == "state":
                new.weight[:-1] = old.weight
            else:
                # Inputs are [state? , a_0, …, a_{n-2}] then the new expert's action (zero column).
                new.weight[:-1, : old.in_features] = old.weight
            prior = self.new_expert_prior if self.new_expert_prior is not None else 1.0 / n
            new.bias[:-1] = old.bias
            new.bias[-1] = torch.logsumexp(old.bias, 0) + math.log(prior / (1.0 - prior))
        self.linear = new

    def forward(self, observation: torch.Tensor, expert_actions: torch.Tensor) -> torch.Tensor:
        """Returns gate weights ``[..., num_experts]`` summing to 1."""
        if self.gate_input == "state":
            x = self.body(observation)
        else:
            acts = expert_actions.flatten(-2)
            x = acts if self.gate_input == "actions" else torch.cat([observation, acts], -1)
        return torch.softmax(self.linear(x), -1)


class CascadeGate(nn.Module):
    """A gate that grows one frozen-after-its-task binary decision per added expert.

    Expert ``k ≥ 1`` owns a discriminator ``d_k(x) = σ(s_k(x))``, "is this state from task ``k``
    rather than an earlier one?", trained during task ``k`` and frozen when the next expert is added.
    The weights are the chain of those decisions, newest first:

        ω_{M−1} = d_{M−1},   ω_k = d_k · Π_{j>k} (1 − d_j),   d_0 ≡ 1,

    so they sum to 1 and a later task can only take states *away from* the older experts where its
    own discriminator claims them; it cannot move states between older experts. With the flat
    softmax gate (:class:`Gate`) every later task retrains the shared logits of the older ones
    (measured on MetaDrive, session 11: the roundabout task moved 6–17 % of circular states to the
    intersection expert). The ``task`` gate loss (``−log ω_own``) is, for the one trainable
    discriminator, the binary cross-entropy of "task ``k``" against "an earlier task".

    Args:
        obs_dim: observation size.
        action_dim: action size (unused: the cascade reads the state).
        num_experts: outputs now (``num_experts − 1`` discriminators; only the newest trains).
        new_expert_prior: the probability ``d_k`` starts with (its bias); ``None`` gives ``1 / M``.
        hidden_sizes: ReLU layers of each discriminator (``()``: a linear one).
    """

    gate_input = "state"

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        num_experts: int = 1,
        new_expert_prior: float | None = None,
        hidden_sizes: Sequence[int] = (),
    ) -> None:
        super().__init__()
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.new_expert_prior = _checked_prior(new_expert_prior)
        self.hidden_sizes = [int(h) for h in hidden_sizes]
        self.discriminators = nn.ModuleList()
        for _ in range(num_experts - 1):
            self.add_expert()

    @property
    def num_experts(self) -> int:
        return len(self.discriminators) + 1

    def _init_head(self, head: nn.Linear) -> None:
        n = self.num_experts
        prior = self.new_expert_prior if self.new_expert_prior is not None else 1.0 / n
        with torch.no_grad():
            head.weight.zero_()
            head.bias.fill_(math.log(prior / (1.0 - prior)))

    def reset(self) -> None:
        """Re-initialises the newest discriminator's output layer (zero weights, the prior's bias)."""
        if self.discriminators:
            self._init_head(self.discriminators[-1][-1])

    def add_expert(self) -> None:
        """Freezes every existing discriminator and adds one for the new expert."""
        for p in self.discriminators.parameters():
            p.requires_grad_(False)
            p.grad = None
        device = next(self.discriminators.parameters()).device if len(self.discriminators) else None
        body, width = _state_body(self.obs_dim, self.hidden_sizes)
        head = nn.Linear(width, 1)
        disc = nn.Sequential(*body, head)
        if device is not None:
            disc = disc.to(device)
        self.discriminators.append(disc)
        self._init_head(head)

    def _scores(self, observation: torch.Tensor) -> torch.Tensor:
        """The discriminators' logits ``s_1 … s_{M−1}`` ``[..., M − 1]`` (empty with one expert)."""
        if not self.discriminators:
            return observation.new_zeros(*observation.shape[:-1], 0)
        return torch.cat([d(observation) for d in self.discriminators], -1)

    def decisions(self, observation: torch.Tensor) -> torch.Tensor:
        """The binary decisions ``d_1 … d_{M−1}`` ``[..., M − 1]`` (empty with one expert)."""
        return torch.sigmoid(self._scores(observation))

    def forward(self, observation: torch.Tensor, expert_actions: torch.Tensor) -> torch.Tensor:
        """Returns gate weights ``[..., num_experts]`` summing to 1."""
        if not self.discriminators:
            return torch.ones(*observation.shape[:-1], 1, dtype=observation.dtype, device=observation.device)
        s = self._scores(observation)
        zero = torch.zeros_like(s[..., :1])
        # log ω_k = log d_k + Σ_{j>k} log(1 − d_j), with log d_0 = 0: the suffix sums of log(1 − d_j).
        later = nn.functional.logsigmoid(-s).flip(-1).cumsum(-1).flip(-1)  # column i: Σ_{j>i} (experts 0…M-2)
        return (torch.cat([zero, nn.functional.logsigmoid(s)], -1) + torch.cat([later, zero], -1)).exp()


class MoPENet(PENNet):
    """Progressive columns whose squashed actions are mixed by a softmax gate (eq. 12): PENNet's
    columns plus the gate (PENNet's ``freeze`` leaves the gate trainable).

    ``forward`` returns ``(action, gate_weights, expert_actions, expert_outputs)``; as a policy it
    writes them to ``action``, ``gate_weights``, ``expert_actions`` (each expert's squashed action,
    what eq. 13 compares) and ``expert_outputs`` (each expert's linear output, before the squash).

    Args:
        obs_dim: observation size (from the env spec).
        action_dim: action size (from the env spec).
        hidden_sizes: hidden widths of every column.
        num_experts: experts to start with.
        gate_input: ``state`` (paper) | ``actions`` (authors' code) | ``both``.
        squash: ``tanh`` | ``clamp`` | ``none``.
        mix: where the squash sits. ``squashed`` (default): each expert's output is squashed, then
            the squashed actions are mixed (the convex mixture stays in [-1, 1]). ``raw`` (the
            authors' code): the experts' linear outputs are mixed, then the mixture is squashed;
            ``expert_actions`` are still each expert's squashed output (what eq. 13 compares).
        new_expert_prior: see :class:`Gate`.
        gate_hidden: hidden widths of the gate before its softmax layer (``[]``: the paper's linear
            gate on the state).
        routing: ``soft`` (eq. 12's mixture) | ``top1``: in eval mode only the expert with the
            largest gate weight acts (its one-hot weights are what ``gate_weights`` reports).
        gate_structure: ``softmax`` (:class:`Gate`, eq. 11: one softmax layer whose old rows keep
            training) | ``cascade`` (:class:`CascadeGate`: one binary decision per added expert,
            frozen after its task; reads the state).
        route_threshold: with ``routing=top1`` and the cascade, the expert that acts is the newest
            ``k`` whose decision ``d_k ≥ route_threshold`` (expert 0 when none is): below 0.5 a
            state the decisions find ambiguous goes to the newer expert, which with
            ``method.column_data=all`` was trained on every earlier task too. ``None`` (default):
            the largest chain weight acts.
        zero_init_output: see :class:`~mope.modules.progressive.PENNet`.
    """

    out_keys = ("action", "gate_weights", "expert_actions", "expert_outputs")

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_sizes: Sequence[int] = (256, 256),
        num_experts: int = 1,
        gate_input: str = "state",
        squash: str = "tanh",
        new_expert_prior: float | None = None,
        mix: str = "squashed",
        gate_hidden: Sequence[int] = (),
        routing: str = "soft",
        gate_structure: str = "softmax",
        route_threshold: float | None = None,
        zero_init_output: bool | str = True,
    ) -> None:
        super().__init__(obs_dim, action_dim, hidden_sizes, num_experts, squash, zero_init_output)
        self.mix = check_choice(mix, MIXES, "policy.mix")
        self.routing = check_choice(routing, ROUTINGS, "policy.routing")
        self.gate_structure = check_choice(gate_structure, GATE_STRUCTURES, "policy.gate_structure")
        if self.gate_structure == "cascade":
            require(gate_input == "state", "policy.gate_input",
                    "the cascade gate reads the state: set policy.gate_input=state or policy.gate_structure=softmax")
            self.gate = CascadeGate(obs_dim, action_dim, num_experts, new_expert_prior, gate_hidden)
        else:
            self.gate = Gate(obs_dim, action_dim, num_experts, gate_input, new_expert_prior, gate_hidden)
        if route_threshold is not None:
            require(self.gate_structure == "cascade" and self.routing == "top1", "policy.route_threshold",
                    "a routing threshold acts on the cascade's decisions at top1 routing: set "
                    "policy.gate_structure=cascade and policy.routing=top1, or policy.route_threshold=null")
            require(isinstance(route_threshold, (int, float)) and not isinstance(route_threshold, bool)
                    and 0.0 < float(route_threshold) < 1.0, "policy.route_threshold",
                    f"must be a probability strictly between 0 and 1 (or null), got {route_threshold!r}")
        self.route_threshold = None if route_threshold is None else float(route_threshold)

    def add_expert(self) -> int:
        """Adds a column (zero output unless ``zero_init_output=False``) and a gate output; returns its index."""
        self.gate.add_expert()
        return super().add_expert()

    def forward(self, observation: torch.Tensor):
        raw = self.columns(observation)
        expert_actions = self._squash(raw)
        weights = self.gate(observation, expert_actions if self.mix == "squashed" else raw)
        if self.routing == "top1" and not self.training:
            # Acting (eval mode): one expert acts alone; training keeps the soft weights, whose
            # gradients the gate needs.
            weights = torch.nn.functional.one_hot(self._acting_expert(weights), weights.shape[-1]).to(weights.dtype)
        return self.mix_experts(weights, expert_actions, raw), weights, expert_actions, raw

    def _acting_expert(self, weights: torch.Tensor) -> torch.Tensor:
        """Top1's expert per row: the largest weight, or with ``route_threshold`` the newest ``k``
        whose cascade decision reaches it (0 when none does). The chain gives the decisions back
        from its weights, d_k = ω_k / (ω_0 + … + ω_k), so the discriminators are not run twice."""
        if self.route_threshold is None or weights.shape[-1] == 1:
            return weights.argmax(-1)
        passed = weights[..., 1:] >= self.route_threshold * weights.cumsum(-1)[..., 1:]  # experts 1 … M-1
        index = torch.arange(1, weights.shape[-1], device=weights.device)
        return (passed * index).amax(-1)

    def mix_experts(self, weights: torch.Tensor, expert_actions: torch.Tensor, expert_outputs: torch.Tensor) -> torch.Tensor:
        """The mixed action (eq. 12) from gate weights ``[..., M]`` and the experts' squashed
        actions / linear outputs ``[..., M, A]`` (so a loss can mix detached experts)."""
        if self.mix == "squashed":
            return (weights.unsqueeze(-1) * expert_actions).sum(-2)
        return self._squash((weights.unsqueeze(-1) * expert_outputs).sum(-2))


@torch.no_grad()
def least_squares_output_update(
    net: MoPENet,
    observation: torch.Tensor,
    target: torch.Tensor,
    expert: int = -1,
    ridge: float = 1e-3,
) -> torch.Tensor:
    """Eq. 14: a least-squares (pseudo-inverse) step on one expert's output layer.

    Solves, per action dimension, ``min_Δ ||c ⊙ (Φ Δ) − (y − H)||² + ridge ||Δ||²`` where Φ are
    the features the expert's output layer reads (plus a bias column), ``y − H`` the residual of
    the mixed action (eq. 14's ``y_t − E_t``) and ``c = ω_m · squash'`` the first-order effect of
    the expert's pre-activation on the mixed action; then adds Δ to that layer's weight and bias.
    The step is exact with ``squash="none"`` and a gate that reads only the state; otherwise it is
    a Gauss-Newton step.

    Args:
        net: the MoPE network (its ``module`` when wrapped as a policy).
        observation: ``[B, obs_dim]`` inputs, e.g. a large batch of W̃_i.
        target: ``[B, action_dim]`` expert actions.
        expert: which expert's output layer to update (default: the newest).
        ridge: Tikhonov damping; keeps the step finite where the expert's gate weight is small.

    Returns:
        The mixed-action MSE (sum over action dims, mean over the batch) after the update.
    """
    require(net.mix == "squashed", "policy.mix", "the least-squares step (eq. 14) needs policy.mix=squashed")
    n = net.num_experts
    m = expert % n
    layer = net.columns.columns[m][-1]
    require(
        layer.weight.requires_grad,
        "method.least_squares",
        f"expert {m} is frozen; the least-squares step applies to the expert being trained",
    )
    out, hidden = net.columns(observation, return_hidden=True)
    expert_actions = net._squash(out)
    weights = net.gate(observation, expert_actions)
    mixed = (weights.unsqueeze(-1) * expert_actions).sum(-2)
    width = net.columns.sizes[-2]
    phi = torch.cat([hidden[:, : (m + 1) * width], torch.ones_like(hidden[:, :1])], -1)
    coef = weights[:, m : m + 1] * squash_derivative(net.squash_name, expert_actions[:, m])
    residual = target - mixed
    eye = torch.eye(phi.shape[1], dtype=phi.dtype, device=phi.device)
    for d in range(target.shape[-1]):
        a = coef[:, d : d + 1] * phi
        delta = torch.linalg.solve(a.T @ a + ridge * eye, a.T @ residual[:, d])
        layer.weight[d] += delta[:-1]
        layer.bias[d] += delta[-1]
    action = net(observation)[0]
    return (action - target).pow(2).sum(-1).mean()
