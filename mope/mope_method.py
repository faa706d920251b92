"""MoPE (Algorithm 1): a new expert column and gate output per task, trained on W̃_i.

What trains on what is the method's ``schedule``:

- ``joint`` (the first implementation): one loss (``weighted``, eq. 13, or ``mixed``) on every
  batch of W̃_i, through the gate and the new column at once. Eq. 13 is linear in the gate weights,
  and the new column reads every older column through its laterals and sees the replay, so it
  becomes the best expert on every state and the gate puts all weight on it (measured: weight 1.00
  on the newest expert after every task, i.e. PEN with extra steps).
- ``split``: two losses on each batch. The new column imitates only the current task's rows
  (its own action, not the mixture: it becomes the expert of the new task); the gate learns on
  every row, history included, from the experts' *detached* outputs, so it can only choose
  among the experts, not change them.
- ``phased``: the same two losses one after the other: the column phase first (the gate does
  not move), then ``gate_phase`` of the steps for the gate alone, on experts that no longer move.

With ``split`` / ``phased`` the gate's loss (``loss``) is ``task`` (default: cross-entropy against
the expert of the row's own task, a task recogniser over states with no task label at test time),
``classify`` (cross-entropy against each row's lowest-error expert), ``weighted`` (eq. 13 on the
detached experts) or ``mixed`` (the MSE of the mixture, as the authors' code). The gate's form is
the policy's (``policy.gate_structure``: a softmax layer, or a cascade of per-task binary decisions
frozen after their task). On MetaDrive eq. 13 still collapsed the gate onto
one expert: a new column starts as the worst expert everywhere, eq. 13 drives its weight to ~0 and
its gradient (∝ the weight) vanishes there; the cross-entropy's does not (docs/results.md).
"""

from __future__ import annotations

import torch
from torch import nn

from mope.cl_baselines.losses import gate_entropy
from mope.cl_baselines.pen import PEN
from mope.config import check_choice, require
from mope.modules import least_squares_output_update, unwrap
from mope.replay.buffers import DataSource

MOPE_LOSSES = ("weighted", "mixed", "classify", "task")
SCHEDULES = ("joint", "split", "phased")
COLUMN_DATA = ("current", "all")


class MoPE(PEN):
    """Grows like PEN; the gate mixes every expert; old columns frozen, the gate always trains.

    Args:
        loss: the loss of the ``joint`` schedule and the gate's loss of the others:
            ``weighted``: ``Σ_m ω_m ||h_m − y||²`` (eq. 13) | ``mixed``: ``||Σ_m ω_m h_m − y||²``
            (the authors' code) | ``classify`` (``split`` / ``phased`` only): ``−log ω_{m*}`` with
            ``m*`` each row's lowest-error expert, i.e. eq. 13's minimiser learnt as a classifier,
            whose gradient does not vanish where the softmax has saturated on the wrong expert.
        schedule: ``joint`` | ``split`` | ``phased`` (see the module docstring).
        column_data: ``split`` / ``phased``: the rows the new column imitates: ``current`` (the
            task's own rows) | ``all`` (the whole batch, history included, as PEN).
        gate_phase: ``phased``: the share of a task's steps that train the gate (the last ones).
            ``task`` (``split`` / ``phased`` only): ``−log ω_{k}`` with ``k`` the expert trained on
            the row's own task (the batch's ``task_id``): the gate learns to recognise the task from
            the state alone (it sees no task label at test time), so each scenario is routed to its
            own frozen expert.
        gate_balance: weight the gate's per-row loss so that every task present in the batch counts
            equally (by its rows' ``task_id``): with the history a sixth of each batch, the rows of
            the oldest task are otherwise a few percent of the gate's loss, and a capacity-limited
            gate gives their states to a newer expert.
        gate_margin: ``classify`` only: a row's target is the earliest expert whose imitation
            error is within this of the lowest, so a new expert takes a state from an older one
            only where it is clearly better.
        reset_gate: re-initialise the gate before every task after the first (zero weights,
            equal old shares, ``policy.new_expert_prior`` for the new expert), as the authors'
            code builds a new gate per task.
        entropy_weight: weight β of ``loss_gate_entropy`` = β · mean gate entropy (eqs. 16–17):
            β > 0 makes the gate sparser (lower entropy), β < 0 smoother; 0 is off.
        least_squares: after gradient training, apply eq. 14's least-squares step to the new
            expert's output layer on ``least_squares_samples`` samples of W̃_i, then freeze.
        least_squares_samples: batch size of that step.
        ridge: its damping.
        **kwargs: see :class:`~mope.cl_baselines.pen.PEN` (``history_ratio``) and
            :class:`~mope.cl_baselines.base.Method` (``tolerance`` is Algorithm 1's Γ).
    """

    default_policy = "mope"

    data_attributes = ("_source",)

    def __init__(
        self,
        loss: str = "task",
        schedule: str = "split",
        column_data: str = "current",
        gate_phase: float = 0.3,
        reset_gate: bool = False,
        gate_margin: float = 0.0,
        gate_balance: bool = True,
        entropy_weight: float = 0.0,
        least_squares: bool = False,
        least_squares_samples: int = 4096,
        ridge: float = 1e-3,
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        self.loss_kind = check_choice(loss, MOPE_LOSSES, "method.loss")
        self.schedule = check_choice(schedule, SCHEDULES, "method.schedule")
        require(not (self.loss_kind in ("classify", "task") and self.schedule == "joint"), "method.loss",
                f"{self.loss_kind} trains the gate alone: use it with method.schedule=split or phased")
        self.column_data = check_choice(column_data, COLUMN_DATA, "method.column_data")
        require(isinstance(gate_phase, (int, float)) and 0.0 < gate_phase < 1.0, "method.gate_phase",
                f"got {gate_phase!r}; the gate's share of a task's steps must be in (0, 1)")
        self.gate_phase = float(gate_phase)
        self.reset_gate = bool(reset_gate)
        require(isinstance(gate_margin, (int, float)) and gate_margin >= 0, "method.gate_margin",
                f"got {gate_margin!r}; it must be a number >= 0 (an imitation error)")
        self.gate_margin = float(gate_margin)
        require(isinstance(gate_balance, bool), "method.gate_balance", f"got {gate_balance!r}; use true or false")
        self.gate_balance = gate_balance
        require(isinstance(entropy_weight, (int, float)) and not isinstance(entropy_weight, bool),
                "method.entropy_weight", f"got {entropy_weight!r}; give a number (> 0 sparser, < 0 smoother, 0 off)")
        self.entropy_weight = float(entropy_weight)
        self.least_squares, self.least_squares_samples, self.ridge = least_squares, int(least_squares_samples), ridge
        self._source: DataSource | None = None
        self._task, self._step, self._column_steps, self._last_phase = 0, 0, None, "all"

    # --- training ---------------------------------------------------------------------
    def before_task(self, task_id: int, policy: nn.Module) -> nn.Module:
        require(hasattr(unwrap(policy), "gate"), "method.policy", "MoPE mixes experts with a gate: use policy=mope")
        self._task = task_id
        policy = super().before_task(task_id, policy)
        if self.reset_gate and task_id > 0:
            unwrap(policy).gate.reset()
        return policy

    def begin_fit(self, steps: int) -> None:
        self._step = 0
        self._column_steps = int(round(steps * (1.0 - self.gate_phase))) if self.schedule == "phased" else None

    def train_data(self, task_id: int, current: DataSource, history: DataSource | None) -> DataSource:
        self._source = super().train_data(task_id, current, history)
        return self._source

    def phase(self, num_experts: int) -> str:
        """What the current step trains: ``all`` (joint), ``both`` (split), ``column`` or ``gate``."""
        if self.schedule == "joint":
            return "all"
        if num_experts == 1:
            return "column"  # one expert: its weight is 1, there is no gate to train
        if self.schedule == "split":
            return "both"
        return "column" if self._column_steps is None or self._step < self._column_steps else "gate"

    def loss(self, batch, output, policy) -> dict[str, torch.Tensor]:
        weights, experts = output.get("gate_weights"), output.get("expert_actions")
        phase = self._last_phase = self.phase(weights.shape[-1])
        self._step += 1
        if phase == "all":
            if self.loss_kind == "mixed":
                return super().loss(batch, output, policy)
            per_expert = self.imitation_error(experts, batch)  # [B, M]
            return {"loss_bc": (weights * per_expert).sum(-1).mean()}
        out = {}
        if phase in ("column", "both"):
            out["loss_bc"] = self._column_loss(batch, experts[..., -1, :])
        if phase in ("gate", "both"):
            out["loss_gate"] = self._gate_loss(batch, output, policy)
        return out

    def _column_loss(self, batch, action: torch.Tensor) -> torch.Tensor:
        """The new column's own imitation loss, on the current task's rows (``column_data``)."""
        error = self.imitation_error(action, batch)
        if self.column_data == "current" and "task_id" in batch.keys():
            mask = (batch.get("task_id") == self._task).to(error.dtype)
            return (error * mask).sum() / mask.sum().clamp_min(1.0)
        return error.mean()

    def _gate_loss(self, batch, output, policy) -> torch.Tensor:
        """The gate's loss on the experts' detached outputs (eq. 13, the mixture's MSE, or the
        cross-entropy of the gate against each row's lowest-error expert)."""
        weights, experts = output.get("gate_weights"), output.get("expert_actions").detach()
        if self.loss_kind == "task":
            # Expert k was trained on task k; rows of the current task go to the newest expert. A batch
            # without task_id (a bare task buffer, not the loop's replay) is the current task's.
            if "task_id" in batch.keys():
                task = batch.get("task_id").long().reshape(-1)
            else:
                task = torch.full(weights.shape[:1], self._task, dtype=torch.long)
            own = task.clamp(0, weights.shape[-1] - 1).reshape(-1, 1)
            return self._gate_mean(-weights.clamp_min(1e-12).log().gather(-1, own).squeeze(-1), batch)
        if self.loss_kind == "classify":
            error = self.imitation_error(experts, batch)
            # The earliest expert within `gate_margin` of the lowest error: ties go to the older,
            # trained experts (the paper's conservative selection).
            near = error <= error.min(-1, keepdim=True).values + self.gate_margin
            best = near.to(torch.int8).argmax(-1, keepdim=True)
            return self._gate_mean(-weights.clamp_min(1e-12).log().gather(-1, best).squeeze(-1), batch)
        if self.loss_kind == "weighted":
            return self._gate_mean((weights * self.imitation_error(experts, batch)).sum(-1), batch)
        mixed = unwrap(policy).mix_experts(weights, experts, output.get("expert_outputs").detach())
        return self._gate_mean(self.imitation_error(mixed, batch), batch)

    def _gate_mean(self, per_row: torch.Tensor, batch) -> torch.Tensor:
        """The mean of the gate's per-row loss; with ``gate_balance``, each task present in the batch
        weighs the same (rows weighted by one over their task's count)."""
        if not self.gate_balance or "task_id" not in batch.keys():
            return per_row.mean()
        task = batch.get("task_id").long().reshape(-1)
        w = 1.0 / torch.bincount(task)[task].to(per_row.dtype)
        return (per_row * w).sum() / w.sum()

    def extra_losses(self, batch, policy, output) -> dict[str, torch.Tensor]:
        weights = output.get("gate_weights")
        if self.entropy_weight == 0 or getattr(self, "_last_phase", "all") == "column":
            return {}
        return {"loss_gate_entropy": self.entropy_weight * gate_entropy(weights).mean()}

    def after_task(self, task_id: int, policy: nn.Module, data: DataSource) -> None:
        if self.least_squares:
            batch = (self._source or data).sample(self.least_squares_samples)
            least_squares_output_update(
                unwrap(policy), batch.get("observation"), batch.get(self.target_key), ridge=self.ridge
            )
        super().after_task(task_id, policy, data)
