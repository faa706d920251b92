"""The SAC agent: actor and twin critics as TorchRL modules, ``SACLoss``, and its fused update.

Two update paths train the same parameters with the same losses:

- ``sacloss``: TorchRL's ``SACLoss`` on a TensorDict batch, as the TorchRL recipes do.
- ``fused`` (default): :class:`FusedSACUpdate` computes ``SACLoss``'s three losses on plain tensors,
  reading the loss module's own parameter containers (actor, stacked twin-Q weights and their
  targets, ``log_alpha``). The twin Qs run as one batched ensemble (stacked weights,
  ``bmm``), and the TensorDict work of the loss is skipped; it is ~1.5x faster on the CPU
  (``benchmarks/sac_speed.py``), and ``tests/test_sac.py`` checks that its losses equal
  ``SACLoss``'s on the same batch and random draws.

Both paths share one Adam optimiser (groups: actor, critic, alpha) and ``SoftUpdate``, so a
checkpoint written by one loads into the other.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModule
from torch import nn
from torchrl.data import TensorSpec
from torchrl.modules import MLP, NormalParamExtractor, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate
from torchrl.objectives.sac import compute_rsample_log_prob

ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU, "silu": nn.SiLU}
UPDATES = ("fused", "sacloss")
#: The replay-buffer keys an update reads (everything else a collector writes is dropped).
BATCH_KEYS = ("observation", "action", ("next", "observation"), ("next", "reward"), ("next", "terminated"),
              ("next", "done"))


def make_actor(obs_dim: int, action_spec: TensorSpec, hidden: list[int], activation: str = "relu") -> ProbabilisticActor:
    """The tanh-Gaussian policy ``observation -> (loc, scale) -> action``.

    Args:
        obs_dim: the observation size (from the env's observation spec).
        action_spec: the env's bounded action spec; its bounds scale the tanh.
        hidden: hidden layer widths.
        activation: a key of :data:`ACTIVATIONS`.
    """
    act_dim = int(action_spec.shape[-1])
    net = nn.Sequential(
        MLP(in_features=obs_dim, out_features=2 * act_dim, num_cells=list(hidden), activation_class=ACTIVATIONS[activation]),
        NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=1e-4),
    )
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high, "tanh_loc": False},
        return_log_prob=True,
        default_interaction_type=InteractionType.RANDOM,
    )


class ActorHead:
    """The parts of a :func:`make_actor` policy as plain callables: the network
    ``observation -> (loc, scale)`` and its tanh-Gaussian, so that code needing the distribution
    or the deterministic (mean) action does not unwrap ``ProbabilisticActor`` by hand.

    Args:
        actor: a policy built by :func:`make_actor` (or loaded from a ``policy.pt``).
    """

    def __init__(self, actor: ProbabilisticActor):
        self.net: nn.Module = actor.module[0].module  # observation -> (loc, scale)
        prob = actor.module[-1]
        self.dist_class = prob.distribution_class
        self.dist_kwargs = dict(prob.distribution_kwargs)

    def distribution(self, loc: torch.Tensor, scale: torch.Tensor):
        """The action distribution (TanhNormal within the action bounds) of ``(loc, scale)``."""
        return self.dist_class(loc, scale, **self.dist_kwargs)

    def params(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(loc, scale)`` of the Gaussian before the tanh."""
        return self.net(obs)

    def deterministic_action(self, obs: torch.Tensor) -> torch.Tensor:
        """The actor's deterministic action: the distribution's ``deterministic_sample``."""
        return self.distribution(*self.net(obs)).deterministic_sample


def make_qvalue(obs_dim: int, act_dim: int, hidden: list[int], activation: str = "relu",
                layer_norm: bool = False) -> ValueOperator:
    """One critic ``(observation, action) -> state_action_value``; ``SACLoss`` makes the twin.

    Args:
        layer_norm: a LayerNorm after every hidden linear layer, before its activation (RLPD, Ball
            et al. 2023: it bounds the critic's extrapolation to actions the data never showed,
            which is what lets a critic learn from demonstrations without the actor chasing its
            errors off them).
    """
    norm = dict(norm_class=nn.LayerNorm, norm_kwargs=[{"normalized_shape": h} for h in hidden]) if layer_norm else {}
    return ValueOperator(
        MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=list(hidden), activation_class=ACTIVATIONS[activation],
            **norm),
        in_keys=["observation", "action"],
    )


def make_loss(actor: ProbabilisticActor, qvalue: ValueOperator, action_spec: TensorSpec, cfg: Any) -> tuple[SACLoss, SoftUpdate]:
    """``SACLoss`` with twin Qs and automatic entropy (target −|A| by default), and its target updater.

    Args:
        cfg: the ``expert`` config node (``gamma``, ``tau``, ``alpha_init``, ``target_entropy``).
    """
    loss = SACLoss(actor, qvalue, num_qvalue_nets=2, action_spec=action_spec, alpha_init=float(cfg.alpha_init),
                   target_entropy=cfg.target_entropy, loss_function="l2", delay_qvalue=True)
    loss.make_value_estimator(gamma=float(cfg.gamma))
    return loss, SoftUpdate(loss, tau=float(cfg.tau))


def make_optimizer(loss: SACLoss, cfg: Any) -> torch.optim.Adam:
    """One Adam over the actor, both critics and ``log_alpha``, with a learning rate per group."""
    return torch.optim.Adam(
        [
            {"params": list(loss.actor_network_params.values(True, True)), "lr": float(cfg.lr.actor)},
            {"params": list(loss.qvalue_network_params.values(True, True)), "lr": float(cfg.lr.critic)},
            {"params": [loss.log_alpha], "lr": float(cfg.lr.alpha)},
        ],
        fused=True,  # one CPU kernel for all parameters: ~2.5x faster than foreach here
    )


def _layers(params: TensorDictBase, module: nn.Sequential, prefix: tuple[str, ...]) -> list:
    """``module``'s children as ``("linear", weight, bias)`` / ``("norm", weight, bias, eps)`` (read
    from ``params``) or ``("fn", child)``."""
    out = []
    for name, child in module.named_children():
        if isinstance(child, nn.Linear):
            out.append(("linear", params.get(prefix + (name, "weight")), params.get(prefix + (name, "bias"))))
        elif isinstance(child, nn.LayerNorm):
            out.append(("norm", params.get(prefix + (name, "weight")), params.get(prefix + (name, "bias")), child.eps))
        elif isinstance(child, (nn.ReLU, nn.Tanh, nn.ELU, nn.SiLU, nn.Identity)):
            out.append(("fn", child))
        else:
            raise TypeError(f"the fused SAC update supports Linear, LayerNorm and activation layers in the critics, "
                            f"not {type(child).__name__}; "
                            "use expert.update=sacloss")
    return out


def _ensemble_forward(layers: list, x: torch.Tensor, detach: bool = False) -> torch.Tensor:
    """Runs all ensemble members on ``x`` (``[B, in]`` shared, or ``[E, B, in]``) -> ``[E, B, out]``."""
    for kind, *rest in layers:
        if kind == "fn":
            x = rest[0](x)
            continue
        w, b = rest[:2]
        if detach:
            w, b = w.detach(), b.detach()
        if kind == "norm":  # per-member affine LayerNorm: w, b are [E, H]
            x = torch.nn.functional.layer_norm(x, x.shape[-1:], eps=rest[2]) * w.unsqueeze(-2) + b.unsqueeze(-2)
            continue
        if x.dim() == 2:
            x = torch.matmul(x, w.transpose(1, 2)) + b.unsqueeze(1)
        else:
            x = torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2))
    return x


class FusedSACUpdate:
    """``SACLoss``'s losses on plain tensors, with the twin Qs as one batched ensemble.

    It reads ``loss``'s parameters in place (no copies), so the optimiser, ``SoftUpdate``, the
    checkpoint and the collector's policy all stay those of the ``SACLoss``. The random draws
    happen in ``SACLoss``'s order (next action, then current action), so with the same seed the
    losses match ``loss(batch)`` to float precision.

    Args:
        loss: the ``SACLoss`` (v2, twin Q, TD(0) value estimator).
        actor: the policy passed to ``loss``.
    """

    def __init__(self, loss: SACLoss, actor: ProbabilisticActor):
        self.loss = loss
        self.head = ActorHead(actor)
        qnet = loss.qvalue_network.module
        self.q_layers = _layers(loss.qvalue_network_params, qnet, ("module",))
        self.target_q_layers = _layers(loss.target_qvalue_network_params, qnet, ("module",))
        self.gamma = float(loss.value_estimator.gamma)

    def _sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return compute_rsample_log_prob(self.head.distribution(*self.head.params(obs)))

    def _q(self, layers: list, obs_h: torch.Tensor, action: torch.Tensor, detach: bool = False) -> torch.Tensor:
        """The ensemble's Q values ``[E, B, 1]`` given the observation's share of the first layer.

        The first layer of ``Q(s, a)`` is split as ``W_s s + W_a a + b``, so ``W_s s`` is computed
        once for the critic loss and reused (detached) for the actor loss.
        """
        _, w, b = layers[0]
        if detach:
            w, b = w.detach(), b.detach()
        x = obs_h + torch.matmul(action, w[..., self.obs_dim:].transpose(1, 2)) + b.unsqueeze(1)
        return _ensemble_forward(layers[1:], x, detach)

    def _obs_h(self, layers: list, obs: torch.Tensor) -> torch.Tensor:
        return torch.matmul(obs, layers[0][1][..., : self.obs_dim].transpose(1, 2))

    def losses(self, obs, action, reward, next_obs, terminated) -> dict[str, torch.Tensor]:
        """The ``loss_actor``, ``loss_qvalue``, ``loss_alpha`` of ``SACLoss`` (plus ``alpha``, ``entropy``).

        Args:
            obs, action, reward, next_obs, terminated: batch tensors ``[B, ...]``; ``reward`` and
                ``terminated`` are ``[B, 1]``.
        """
        loss = self.loss
        self.obs_dim = obs.shape[-1]
        alpha = loss.log_alpha.detach().exp()
        with torch.no_grad():
            next_action, next_log_prob = self._sample(next_obs)
            next_q = self._q(self.target_q_layers, self._obs_h(self.target_q_layers, next_obs), next_action)
            next_value = (next_q - alpha * next_log_prob.unsqueeze(-1)).min(0)[0]
            target = (reward + self.gamma * (~terminated).to(reward.dtype) * next_value).squeeze(-1)
        obs_h = self._obs_h(self.q_layers, obs)
        pred = self._q(self.q_layers, obs_h, action).squeeze(-1)
        loss_qvalue = (pred - target).pow(2).sum(0).mean()
        new_action, log_prob = self._sample(obs)
        q_new = self._q(self.q_layers, obs_h.detach(), new_action, detach=True).min(0)[0].squeeze(-1)
        loss_actor = (alpha * log_prob - q_new).mean()
        loss_alpha = (-loss.log_alpha * (log_prob.detach() + loss.target_entropy)).mean()
        return {"loss_actor": loss_actor, "loss_qvalue": loss_qvalue, "loss_alpha": loss_alpha,
                "alpha": alpha, "entropy": -log_prob.detach().mean(), "q_scale": q_new.detach().abs().mean()}


class SACUpdater:
    """One gradient step of SAC on a replay-buffer batch, by either update path.

    Args:
        loss: the ``SACLoss``.
        actor: its policy.
        target_updater: the ``SoftUpdate`` of the target critics.
        optimizer: from :func:`make_optimizer`.
        mode: ``fused`` or ``sacloss``.
    """

    def __init__(self, loss: SACLoss, actor: ProbabilisticActor, target_updater: SoftUpdate,
                 optimizer: torch.optim.Optimizer, mode: str = "fused"):
        self.loss, self.target_updater, self.optimizer, self.mode = loss, target_updater, optimizer, mode
        self.fused = FusedSACUpdate(loss, actor) if mode == "fused" else None
        self.actor = actor
        self.head = ActorHead(actor)
        self.bc: dict | None = None
        #: While true, :meth:`update` steps only the critics (policy evaluation of the fixed actor):
        #: the critic pre-training phase of a warm-started run (``expert.critic_pretrain_updates``).
        self.critic_only = False

    def set_demonstrations(self, observation: torch.Tensor, action: torch.Tensor, weight: float,
                           batch_size: int, seed: int, scale: str = "fixed") -> None:
        """Adds ``weight * ||mean action(s) - a_demo||^2`` on a batch of demonstration pairs to
        every actor loss (``loss_bc``; Nair et al. 2018's behaviour-cloning term), so that what the
        demonstrations show (e.g. braking before a sharp curve) is not lost before the critic
        has learned its value. Its sampler is a ``torch.Generator`` seeded here (:meth:`bc_state`).

        ``scale="q"`` multiplies the term by the batch's mean ``|Q(s, pi(s))|`` (detached): TD3+BC's
        normalisation (Fujimoto & Gu 2021), so that ``weight`` weighs imitation against the Q term
        at any return scale (TD3+BC's alpha = 2.5 is ``weight = 0.4``). Needs the fused update path,
        which returns that scale (``q_scale``)."""
        if scale not in ("fixed", "q"):
            raise ValueError(f"scale must be fixed or q, got {scale!r}")
        if scale == "q" and self.fused is None:
            raise ValueError("scale='q' needs the fused update path (expert.update=fused)")
        gen = torch.Generator().manual_seed(int(seed))
        self.bc = {"obs": observation, "act": action, "weight": float(weight), "batch": int(batch_size), "gen": gen,
                   "scale": scale}

    def bc_state(self) -> torch.Tensor | None:
        return None if self.bc is None else self.bc["gen"].get_state()

    def load_bc_state(self, state: torch.Tensor | None) -> None:
        if self.bc is not None and state is not None:
            self.bc["gen"].set_state(state)

    def _bc_loss(self) -> torch.Tensor:
        bc = self.bc
        idx = torch.randint(bc["obs"].shape[0], (bc["batch"],), generator=bc["gen"])
        mean = self.head.deterministic_action(bc["obs"][idx])
        return bc["weight"] * (mean - bc["act"][idx]).pow(2).sum(-1).mean()

    def compute(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        """The losses of ``batch`` (keys ``loss_*``, ``alpha``, ``entropy``)."""
        if self.fused is not None:
            nxt = batch.get("next")
            return self.fused.losses(batch.get("observation"), batch.get("action"), nxt.get("reward"),
                                     nxt.get("observation"), nxt.get("terminated"))
        return dict(self.loss(batch).items())

    def update(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        """Steps the optimiser on the sum of the ``loss_*`` terms, then the target critics.

        Returns:
            The detached losses, ``alpha`` and ``entropy``.
        """
        out = self.compute(batch)
        if self.bc is not None and self.bc["weight"] > 0 and not self.critic_only:
            out["loss_bc"] = self._bc_loss()
            if self.bc["scale"] == "q":
                out["loss_bc"] = out["loss_bc"] * out["q_scale"]
        keys = ("loss_qvalue",) if self.critic_only else tuple(k for k in out if k.startswith("loss_"))
        total = sum(out[k] for k in keys)
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        self.optimizer.step()
        self.target_updater.step()
        return {k: v.detach() for k, v in out.items()}


class ExpertPolicy(nn.Module):
    """The expert's deterministic action (the label), optionally executed with Gaussian noise."""

    def __init__(self, actor, noise_std: float):
        super().__init__()
        self.head = ActorHead(actor)
        self.net = self.head.net  # a registered submodule, so .eval() / .to() reach it
        self.noise_std = float(noise_std)

    def forward(self, obs: torch.Tensor):
        loc, scale = self.head.params(obs)
        mean = self.head.distribution(loc, scale).deterministic_sample
        low, high = self.head.dist_kwargs["low"], self.head.dist_kwargs["high"]
        executed = mean if self.noise_std == 0 else torch.clamp(mean + self.noise_std * torch.randn_like(mean), low, high)
        return executed, mean, loc, scale
