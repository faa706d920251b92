"""The hook interface every continual-learning method implements.

The loop owns the order of things; a method only answers questions at fixed points:

``before_task`` → (``train_data`` → ``fit_task``: ``begin_fit``, then ``loss`` + ``extra_losses`` per step) →
``after_task`` → evaluation: ``begin_eval``, then per episode ``begin_episode`` → ``act`` per step →
``observe_episode``.

Hooks return what they add (a policy, a data source, ``loss_*`` tensors); they never reach
into the loop's state. A method may keep its own state (EWC's Fisher, OWL's bandit).
"""

from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase
from torch import nn

from mope.cl_baselines.losses import IMITATION_LOSSES, imitation_error
from mope.config import check_choice
from mope.replay.buffers import DataSource


class Method:
    """Plain behaviour cloning, task after task; every hook a no-op. Subclasses override a few.

    Args:
        imitation: ``mse`` (eq. 5) | ``kl`` (see :mod:`mope.cl_baselines.losses`).
        target_key: the batch key holding the expert's action.
        expert_pre_tanh: for ``kl``: ``action_loc``/``action_scale`` are the expert's Gaussian
            before its tanh (TorchRL's TanhNormal, as ``mope.experts.datasets`` writes them).
        tolerance: Algorithm 1's Γ: after the configured steps ``fit_task`` keeps training while
            the output difference (the policy's imitation error on fresh batches) exceeds it.
            ``None`` switches it off.
        tolerance_max_steps: cap on those extra steps.
        tolerance_check_every: steps between two checks of the output difference.
        seed: seeds the method's own draws (the split of each batch, OWL's bandit); task ``i``
            draws from ``seed + i`` (``None``: the global RNG).
        name: the method's name (``conf/method/<name>.yaml`` sets it; default: the class's
            :attr:`default_name`).
        policy: the ``conf/policy`` network it trains (the loop passes ``cfg.policy.name``;
            default: :attr:`default_policy`).
    """

    #: The ``conf/policy`` network this method trains unless the config names another.
    default_policy = "mlp"
    #: The method's name when none is given (the lower-cased class name).
    default_name: str | None = None

    def __init__(
        self,
        imitation: str = "mse",
        target_key: str = "action",
        expert_pre_tanh: bool = True,
        tolerance: float | None = None,
        tolerance_max_steps: int = 0,
        tolerance_check_every: int = 100,
        seed: int | None = None,
        name: str | None = None,
        policy: str | None = None,
    ) -> None:
        self.seed = None if seed is None else int(seed)
        self.imitation = check_choice(imitation, IMITATION_LOSSES, "method.imitation")
        self.target_key = target_key
        self.expert_pre_tanh = bool(expert_pre_tanh)
        self.tolerance = tolerance
        self.tolerance_max_steps = int(tolerance_max_steps)
        self.tolerance_check_every = int(tolerance_check_every)
        self.name = str(name or self.default_name or type(self).__name__.lower())
        self.policy_name = str(policy or self.default_policy)

    # --- training -----------------------------------------------------------------------
    def before_task(self, task_id: int, policy: nn.Module) -> nn.Module:
        """Called before task ``task_id`` trains; returns the policy to train (may grow it)."""
        return policy

    def train_data(
        self, task_id: int, current: DataSource, history: DataSource | None
    ) -> DataSource:
        """What task ``task_id`` trains on, given its buffer and the reservoir of earlier tasks."""
        return current

    def task_steps(self, task_id: int, steps: int) -> int:
        """The gradient steps task ``task_id`` trains for, given ``continual.steps_per_task``
        (called after :meth:`train_data`; a method whose data grows may scale it)."""
        return int(steps)

    def begin_fit(self, steps: int) -> None:
        """Called by ``fit_task`` before a task's ``steps`` gradient steps (a method with phases
        counts its steps from here)."""

    def imitation_error(
        self, action: torch.Tensor, batch: TensorDictBase, scale: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Per-sample imitation loss of ``action`` (with the policy's Gaussian ``scale``, if any)."""
        return imitation_error(
            action, batch, self.imitation, self.target_key, scale=scale, pre_tanh=self.expert_pre_tanh
        )

    def loss(self, batch: TensorDictBase, output: TensorDictBase, policy: nn.Module) -> dict[str, torch.Tensor]:
        """The task loss from one forward pass ``output = policy(batch)``: ``{"loss_bc": …}``.
        A Gaussian policy head that writes ``scale`` gets the KL loss against it."""
        error = self.imitation_error(output.get("action"), batch, output.get("scale", None))
        return {"loss_bc": error.mean()}

    def extra_losses(
        self, batch: TensorDictBase, policy: nn.Module, output: TensorDictBase
    ) -> dict[str, torch.Tensor]:
        """More ``loss_*`` terms (EWC's penalty, MoPE's gate entropy); ``output`` is the step's
        forward pass, passed so a term that needs it does not run the policy again."""
        return {}

    def after_task(self, task_id: int, policy: nn.Module, data: DataSource) -> None:
        """Called after task ``task_id`` trained; ``data`` is that task's own buffer W_i."""

    def _task_seed(self, task_id: int) -> int | None:
        """A per-task seed from the method's ``seed`` option (``None`` stays ``None``)."""
        return None if self.seed is None else int(self.seed) + task_id

    # --- evaluation ---------------------------------------------------------------------
    # Episodes may run concurrently (``mope.eval`` batches them); ``slot`` names one running
    # episode, never a task.
    def begin_eval(self, policy: nn.Module, task_hint: int | None = None) -> None:
        """A new evaluation stream starts (e.g. the next scenario). ``task_hint`` is the index of
        the scenario's task in the stream (``None``: not a task). Methods must not use it: it
        exists for oracle reference rows (OWL's ``head_selection=oracle``), labelled as such."""

    def begin_episode(self, slot: int = 0) -> None:
        """An episode starts in ``slot``."""

    @torch.no_grad()
    def act(
        self, policy: nn.Module, tensordict: TensorDictBase, slots: Sequence[int] | None = None
    ) -> TensorDictBase:
        """Writes the test-time ``action`` into ``tensordict`` (a TorchRL-style policy call).

        Args:
            policy: the trained policy.
            tensordict: ``observation`` ``[n, obs_dim]`` (or one unbatched observation).
            slots: the episode slot of each row (``None``: all rows are slot 0).
        """
        return policy(tensordict)

    def episode_info(self, slot: int = 0) -> dict:
        """What the method decided for the test episode in ``slot`` that is worth keeping per
        episode (OWL: the head that drove it); called at its end, before :meth:`observe_episode`.
        The values land in the episode's record (``episodes_task_<t>.json``)."""
        return {}

    def observe_episode(self, return_: float, slot: int = 0) -> None:
        """Feedback at the end of the test episode in ``slot`` (OWL's bandit learns from it)."""

    # --- checkpointing ------------------------------------------------------------------
    #: Attributes that hold data sources: not checkpointed, rebuilt when the loop replays the
    #: stream's ``train_data`` calls on resume.
    data_attributes: tuple[str, ...] = ()
    #: Attributes set from the config's test-time keys (``mope.continual.TEST_TIME_KEYS``, e.g. OWL's
    #: ``head_selection``): not checkpointed, and kept as this instance has them when a checkpoint
    #: is loaded, so that ``continual.trained_from`` evaluates another run's state with this config.
    test_time_attributes: tuple[str, ...] = ()

    def state_dict(self) -> dict:
        """The method's learned state (EWC's Fisher and anchors, OWL's bandit…), for a checkpoint."""
        skip = (*self.data_attributes, *self.test_time_attributes)
        return {k: v for k, v in vars(self).items() if k not in skip}

    def load_state_dict(self, state: dict) -> None:
        """Restores what :meth:`state_dict` returned (test-time attributes in ``state``, which
        checkpoints written before they were declared hold, are ignored)."""
        vars(self).update({k: v for k, v in state.items() if k not in self.test_time_attributes})

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, policy={self.policy_name!r}, imitation={self.imitation!r})"
