"""Fitting one task: the simulator-free inner loop the continual loop calls once per task."""

from __future__ import annotations

import math
import time
from collections import defaultdict
from typing import Callable

import torch
from tensordict import TensorDictBase
from torch import nn

from mope.cl_baselines.base import Method
from mope.config import require
from mope.errors import TrainingError
from mope.modules.averaging import ParameterEMA
from mope.replay.buffers import DataSource


def forward(policy: nn.Module, batch: TensorDictBase) -> TensorDictBase:
    """The policy's outputs on ``batch``'s inputs, in a new TensorDict (``batch`` is untouched,
    so its expert ``action`` is not overwritten by the policy's)."""
    return policy(batch.select(*policy.in_keys))


@torch.no_grad()
def output_difference(
    policy: nn.Module, method: Method, source: DataSource, batch_size: int, batches: int = 4
) -> float:
    """Algorithm 1's output difference δ: the mean imitation error of the policy's action on
    ``batches`` fresh batches of ``source``."""
    total = 0.0
    for _ in range(batches):
        batch = source.sample(batch_size)
        total += float(method.imitation_error(forward(policy, batch).get("action"), batch).mean())
    return total / batches


def train_until_within_tolerance(
    train_steps: Callable[[int], None],
    difference: Callable[[], float],
    tolerance: float,
    max_steps: int,
    check_every: int = 100,
) -> tuple[int, float]:
    """Algorithm 1, lines 7–10: while δ > Γ, keep updating (at most ``max_steps`` more steps).

    Args:
        train_steps: runs the given number of gradient steps.
        difference: returns the current output difference δ.
        tolerance: Γ.
        max_steps: cap on the extra steps.
        check_every: steps between two evaluations of δ.

    Returns:
        ``(extra_steps, δ)`` at the end.
    """
    done, delta = 0, difference()
    while delta > tolerance and done < max_steps:
        n = min(check_every, max_steps - done)
        train_steps(n)
        done += n
        delta = difference()
    return done, delta


#: ``continual.lr_schedule``: ``constant``; ``cosine`` (half a cosine from ``lr`` to
#: ``lr · lr_final_ratio`` over the task's steps); ``step`` (× ``√lr_final_ratio`` at 50 % and again
#: at 75 % of the steps, so it also ends at ``lr · lr_final_ratio``).
LR_SCHEDULES = ("constant", "cosine", "step")


def lr_at(step: int, steps: int, lr: float, schedule: str = "constant", final_ratio: float = 0.01) -> float:
    """The learning rate of gradient step ``step`` (0-based) of ``steps`` under ``schedule``
    (:data:`LR_SCHEDULES`); steps past ``steps`` (Algorithm 1's extra steps) keep the last rate."""
    if schedule == "constant" or steps <= 0:
        return lr
    frac = min(step, steps) / steps
    if schedule == "cosine":
        return lr * (final_ratio + (1 - final_ratio) * 0.5 * (1 + math.cos(math.pi * frac)))
    if schedule == "step":
        return lr * math.sqrt(final_ratio) ** ((frac >= 0.5) + (frac >= 0.75))
    raise ValueError(f"unknown learning-rate schedule {schedule!r}; one of {LR_SCHEDULES}")


def fit_task(
    policy: nn.Module,
    method: Method,
    data_source: DataSource,
    steps: int,
    batch_size: int,
    lr: float,
    *,
    weight_decay: float = 0.0,
    grad_clip: float | None = None,
    log_every: int = 100,
    log_fn: Callable[[int, dict[str, float]], None] | None = None,
    lr_schedule: str = "constant",
    lr_final_ratio: float = 0.01,
    validate: Callable[[], dict[str, float]] | None = None,
    validate_every: int = 500,
    keep_best: bool = False,
    ema_decay: float | None = None,
) -> dict[str, float]:
    """Trains ``policy`` on one task with ``method``'s losses; then applies the method's Γ.

    Builds a fresh Adam over the parameters that require gradients (so call it after
    ``method.before_task`` grew or froze the policy). Each step samples a batch, runs one forward
    pass, sums every ``loss*`` entry of ``method.loss`` and ``method.extra_losses`` and steps.

    Args:
        policy: the TensorDict policy.
        method: its continual method (losses, Γ settings).
        data_source: what ``method.train_data`` returned.
        steps: gradient steps before the tolerance check.
        batch_size: samples per step.
        lr: Adam learning rate.
        weight_decay: Adam weight decay.
        grad_clip: max global gradient norm (``None``: no clipping).
        log_every: steps between two calls of ``log_fn``.
        log_fn: ``log_fn(step, {"train/loss_bc": …})`` with means since the previous call.
        lr_schedule, lr_final_ratio: the learning rate over the ``steps`` (:func:`lr_at`).
        validate: returns held-out losses (``{"val/loss_bc": …}``; the ``val/loss_bc`` entry is the one
            ``keep_best`` minimises); called every ``validate_every`` steps and after the last, and
            passed to ``log_fn``.
        keep_best: at the end, put back the weights of the validation with the lowest ``val/loss_bc``
            (early stopping without stopping: the budget is fixed, the weights are the best seen).
        ema_decay: keep an exponential moving average of the trained parameters (Polyak averaging,
            decay ``min(ema_decay, (1 + t) / (10 + t))`` at step ``t``, so early steps are not
            dominated by the initial weights) and put it into the policy at the end of the fit, after
            Γ's extra steps (``None``: the last iterate). Not with ``keep_best``.

    Returns:
        ``steps`` and ``extra_steps`` (Γ), ``loss_*`` means over the last ``log_every`` steps,
        ``output_difference`` (when Γ is on), ``seconds`` and ``samples_per_s``; with ``validate``
        also its last values and ``best_step`` / ``best_val_loss_bc``.

    Raises:
        TrainingError: a loss term is NaN or infinite (named with the step), before it is applied.
    """
    params = [p for p in policy.parameters() if p.requires_grad]
    require(len(params) > 0, "policy", "no trainable parameters (was everything frozen?)")
    require(ema_decay is None or 0.0 < ema_decay < 1.0, "continual.ema_decay",
            f"got {ema_decay!r}; it must be in (0, 1) (e.g. 0.999) or null (no averaging)")
    require(ema_decay is None or not keep_best, "continual.ema_decay",
            "and continual.validation.keep_best both choose the final weights; set one of them")
    ema = None if ema_decay is None else ParameterEMA(params, ema_decay)
    optimizer = torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)
    schedule = None if lr_schedule == "constant" else torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: lr_at(step, steps, 1.0, lr_schedule, lr_final_ratio))
    window: dict[str, list[float]] = defaultdict(list)
    last: dict[str, float] = {}
    state = {"step": 0}
    val: dict[str, float] = {}
    best: dict = {"loss": math.inf, "step": -1, "weights": None}

    def run_validation() -> None:
        val.clear()
        val.update(validate())
        if log_fn is not None:
            log_fn(state["step"], dict(val))
        loss = val.get("val/loss_bc", math.inf)
        if loss < best["loss"]:
            best.update(loss=loss, step=state["step"],
                        weights={k: v.detach().clone() for k, v in policy.state_dict().items()} if keep_best else None)

    def train_steps(n: int) -> None:
        for _ in range(n):
            batch = data_source.sample(batch_size)
            output = forward(policy, batch)
            losses = {**method.loss(batch, output, policy), **method.extra_losses(batch, policy, output)}
            total = sum(v for k, v in losses.items() if k.startswith("loss"))
            values = {k: float(v.detach()) for k, v in losses.items()}
            values["loss"] = float(total.detach())
            bad = [k for k, v in values.items() if k.startswith("loss") and not math.isfinite(v)]
            if bad:  # stop before the step: one NaN would turn every parameter NaN
                raise TrainingError(
                    f"{bad[0]} is {values[bad[0]]} at training step {state['step'] + 1}; the parameters were "
                    "not updated with it; check the dataset for extreme values, lower continual.lr or set "
                    "continual.grad_clip")
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            if grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(params, grad_clip)
            optimizer.step()
            if schedule is not None:
                schedule.step()
            if ema is not None:
                ema.update()
            state["step"] += 1
            for k, v in values.items():
                window[k].append(v)
            if state["step"] % log_every == 0:
                last.clear()
                last.update({k: sum(v) / len(v) for k, v in window.items()})
                window.clear()
                if log_fn is not None:
                    log_fn(state["step"], {f"train/{k}": v for k, v in last.items()})
            if validate is not None and state["step"] % validate_every == 0:
                run_validation()

    start = time.perf_counter()
    method.begin_fit(steps)
    train_steps(steps)
    stats: dict[str, float] = {"steps": steps, "extra_steps": 0}
    if method.tolerance is not None:
        extra, delta = train_until_within_tolerance(
            train_steps,
            lambda: output_difference(policy, method, data_source, batch_size),
            method.tolerance,
            method.tolerance_max_steps,
            method.tolerance_check_every,
        )
        stats.update(extra_steps=extra, output_difference=delta)
    if validate is not None:
        if state["step"] % validate_every:
            run_validation()
        stats.update(val, best_step=best["step"], best_val_loss_bc=best["loss"])
        if keep_best and best["weights"] is not None and best["step"] != state["step"]:
            policy.load_state_dict(best["weights"])
    if ema is not None:
        ema.copy_to(params)
        stats["ema_decay"] = float(ema_decay)
    seconds = time.perf_counter() - start
    if window:
        last = {k: sum(v) / len(v) for k, v in window.items()}
    stats.update(last)
    stats.update(seconds=seconds, samples_per_s=state["step"] * batch_size / max(seconds, 1e-9))
    return stats
