"""Continual-learning metrics: pure functions of the success matrix ``R[t, j]``.

``R[t, j]`` is the success rate on scenario ``j`` after training task ``t``; scenario ``j < T``
is task ``j``'s own scenario (extra columns, e.g. ``urban``, may follow and are ignored by the
transfer and forgetting metrics). Definitions follow Continual World (Wołczyk et al. 2021) and
GEM (Lopez-Paz & Ranzato 2017).

:func:`cl_metrics` is what a stream loop records after each task (the matrix may still have
unfinished rows); :func:`format_matrix` and :func:`matrix_csv` print and write the matrix.
"""

from __future__ import annotations

import csv
import io
import math
from typing import Callable, Sequence

import numpy as np
from scipy import stats


def _matrix(R) -> np.ndarray:
    R = np.asarray(R, dtype=float)
    if R.ndim != 2 or R.shape[1] < R.shape[0]:
        raise ValueError(
            f"success matrix must be [tasks, scenarios] with scenarios >= tasks, got shape {R.shape}"
        )
    return R


def final_success(R) -> float:
    """Average success over the task scenarios after the last task: ``mean_j R[T-1, j]``, j < T."""
    R = _matrix(R)
    return float(R[-1, : R.shape[0]].mean())


def forgetting_per_task(R) -> np.ndarray:
    """Per task j < T−1: the best success on j before the last task minus the final success,
    ``max_{j <= l < T-1} R[l, j] − R[T-1, j]`` (Chaudhry et al. 2018's forgetting: a task that got
    better after its own training and then dropped counts the whole drop). Empty for one task."""
    R = _matrix(R)
    T = R.shape[0]
    return np.array([R[j : T - 1, j].max() - R[T - 1, j] for j in range(T - 1)])


def forgetting(R) -> float:
    """Mean of :func:`forgetting_per_task` over all tasks but the last (``nan`` for one task)."""
    f = forgetting_per_task(R)
    return float(f.mean()) if f.size else float("nan")


def backward_transfer(R) -> float:
    """GEM's BWT: ``mean_{j<T-1} (R[T-1, j] − R[j, j])``: the final success against the success right
    after each task's own training (≥ −forgetting; equal when no task improved after its training)."""
    R = _matrix(R)
    T = R.shape[0]
    if T < 2:
        return float("nan")
    return float(np.mean([R[T - 1, j] - R[j, j] for j in range(T - 1)]))


def auc(curve: Sequence[float]) -> float:
    """Normalised area under a success curve sampled at equally spaced points of training
    (trapezoidal rule over [0, 1]; a single point is its own value)."""
    y = np.asarray(curve, dtype=float)
    if y.size == 1:
        return float(y[0])
    return float(np.trapezoid(y, dx=1.0 / (y.size - 1)))


def forward_transfer_per_task(auc_cl: Sequence[float], auc_single: Sequence[float]) -> np.ndarray:
    """Continual World's FT_i = (AUC_i − AUC_i^b) / (1 − AUC_i^b).

    Args:
        auc_cl: per task, the AUC (see :func:`auc`) of its success curve while trained in the
            continual run.
        auc_single: per task, the same AUC for a reference trained on that task alone.

    Returns:
        FT per task; ``nan`` where the reference already has AUC 1 (nothing left to transfer).
    """
    a, b = np.asarray(auc_cl, dtype=float), np.asarray(auc_single, dtype=float)
    if a.shape != b.shape:
        raise ValueError(f"auc_cl and auc_single must match, got {a.shape} and {b.shape}")
    room = 1.0 - b
    full = np.isclose(room, 0.0)
    return np.where(full, np.nan, (a - b) / np.where(full, 1.0, room))


def forward_transfer(auc_cl: Sequence[float], auc_single: Sequence[float]) -> float:
    """Mean of :func:`forward_transfer_per_task` (ignoring ``nan``; ``nan`` if all are)."""
    ft = forward_transfer_per_task(auc_cl, auc_single)
    return float(np.nanmean(ft)) if np.isfinite(ft).any() else float("nan")


def forward_transfer_gem(R, baseline: Sequence[float]) -> float:
    """GEM's FWT: ``mean_{i>=1} (R[i-1, i] − b_i)``: success on task i before training on it,
    against ``b_i``, the success of a freshly initialised policy on scenario i."""
    R = _matrix(R)
    b = np.asarray(baseline, dtype=float)
    T = R.shape[0]
    if b.shape[0] < T:
        raise ValueError(f"baseline needs one value per task ({T}), got {b.shape[0]}")
    if T < 2:
        return float("nan")
    return float(np.mean([R[i - 1, i] - b[i] for i in range(1, T)]))


def summary(R) -> dict[str, float]:
    """The metrics a report prints for one run, named as they are logged (``cl/…``)."""
    return {
        "cl/final_success": final_success(R),
        "cl/forgetting": forgetting(R),
        "cl/backward_transfer": backward_transfer(R),
    }


def t_confidence_interval(values, confidence: float = 0.95, axis: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Student-t interval of the mean over seeds (along ``axis``).

    Returns:
        ``(mean, low, high)``; with one seed the interval is ``nan``.
    """
    x = np.asarray(values, dtype=float)
    n = x.shape[axis]
    mean = x.mean(axis=axis)
    if n < 2:
        nan = np.full_like(mean, np.nan)
        return mean, nan, nan
    half = stats.t.ppf(0.5 + confidence / 2, df=n - 1) * x.std(axis=axis, ddof=1) / np.sqrt(n)
    return mean, mean - half, mean + half


def bootstrap_confidence_interval(
    values,
    statistic: Callable[..., np.ndarray] = np.mean,
    confidence: float = 0.95,
    n_resamples: int = 10_000,
    seed: int = 0,
) -> tuple[float, float, float]:
    """Percentile-bootstrap interval of ``statistic`` over seeds (Continual World reports these).

    Returns:
        ``(statistic, low, high)``; with one value the interval is that value.
    """
    x = np.asarray(values, dtype=float).ravel()
    point = float(statistic(x))
    if x.size < 2 or np.all(x == x[0]):
        return point, point, point
    res = stats.bootstrap(
        (x,),
        statistic,
        confidence_level=confidence,
        n_resamples=n_resamples,
        method="percentile",
        rng=np.random.default_rng(seed),
    )
    return point, float(res.confidence_interval.low), float(res.confidence_interval.high)


# ------------------------------------------------------------------- a stream loop's metrics and tables
def cl_metrics(R: np.ndarray, tasks: Sequence[str], names: Sequence[str], R_init: np.ndarray | None) -> dict:
    """Average final success, forgetting, BWT and (GEM) FWT over the task scenarios of a run's matrix.

    Args:
        R: the success matrix ``[tasks, scenarios]``; rows of unfinished tasks are all ``nan``.
        tasks: the stream's task names (row ``t`` is after task ``tasks[t]``).
        names: the evaluation scenarios (the columns of ``R``).
        R_init: success per scenario before the first task (``None``: no FWT).

    Returns:
        ``{"cl/final_success", "cl/avg_success", "cl/forgetting", "cl/bwt"[, "cl/fwt"]}`` with ``None``
        for an undefined value (``cl/final_success`` until the last task is done); ``{}`` when no task is
        done or a task is not among the evaluation scenarios.
    """
    evaluated = np.flatnonzero(~np.isnan(R).all(1))
    # rows up to the last evaluated one (a test-time row evaluates only the last task: earlier rows nan)
    done = int(evaluated[-1]) + 1 if len(evaluated) else 0
    if done == 0 or any(t not in names for t in tasks):
        return {}
    cols = [list(names).index(t) for t in tasks]
    Rt = R[:done][:, cols]
    out = {"cl/final_success": final_success(Rt) if done == len(tasks) else float("nan"),
           "cl/avg_success": float(np.nanmean(R[done - 1])),
           "cl/forgetting": forgetting(Rt), "cl/bwt": backward_transfer(Rt)}
    if R_init is not None and done > 1:
        out["cl/fwt"] = forward_transfer_gem(Rt, R_init[cols][:done])
    return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in out.items()}


def matrix_csv(names: Sequence[str], tasks: Sequence[str], R: np.ndarray) -> str:
    """The matrix as CSV (``success_matrix.csv``): a header ``after_task,<scenario>…``, one row per
    task, four decimals, an empty cell for ``nan``.

    Args:
        names: the column (evaluation scenario) names.
        tasks: the row (task) names.
        R: the matrix ``[tasks, scenarios]``.

    Returns:
        The CSV text.
    """
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["after_task", *names])
    for t, row in enumerate(R):
        w.writerow([tasks[t], *("" if math.isnan(x) else f"{x:.4f}" for x in row)])
    return buf.getvalue()


def format_matrix(names: Sequence[str], tasks: Sequence[str], R: np.ndarray, title: str = "success") -> str:
    """The matrix as an aligned text table (rows: after task t; columns: scenario j).

    Args:
        names: the column (evaluation scenario) names.
        tasks: the row (task) names.
        R: the matrix ``[tasks, scenarios]`` (``nan`` is printed as ``-``).
        title: the matrix's name in the header.

    Returns:
        The table, one line per task after a header line.
    """
    width = max(12, *(len(n) + 2 for n in names))
    lines = [f"{title + ' after task':<22}" + "".join(f"{n:>{width}}" for n in names)]
    for t, row in enumerate(R):
        cells = "".join(f"{'-':>{width}}" if math.isnan(x) else f"{x:>{width}.3f}" for x in row)
        lines.append(f"{f'{t}: {tasks[t]}':<22}" + cells)
    return "\n".join(lines)
