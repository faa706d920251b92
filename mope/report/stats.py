"""The report's statistics: per method, the mean and Student-t interval over seeds of each number it shows.

Final success per scenario and the CL metrics (Table 1's :class:`Row`), mean success matrices, and the
success per case-generalization iteration (Fig. 4). Everything here is computed from :class:`Run`
records; nothing is drawn or written.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from mope.metrics import cl_metrics, t_confidence_interval
from mope.report.runs import Run, float_matrix, method_rank

#: Per-run metrics of the table: (results.json key, column title).
CL_COLUMNS = (("cl/final_success", "average"), ("cl/forgetting", "forgetting"), ("cl/bwt", "BWT"),
              ("cl/fwt", "FWT"))
#: What a table shows where a number is undefined.
DASH = "—"


@dataclass
class Stat:
    """Mean and confidence interval of one quantity over seeds (``nan`` interval for one seed)."""

    mean: float
    low: float
    high: float
    n: int

    @classmethod
    def of(cls, values: Sequence[float], confidence: float = 0.95) -> "Stat":
        """The statistic of ``values`` (one per seed); ``None`` and non-finite values are left out."""
        x = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)
        if x.size == 0:
            return cls(math.nan, math.nan, math.nan, 0)
        mean, low, high = t_confidence_interval(x, confidence=confidence)
        return cls(float(mean), float(low), float(high), int(x.size))

    @property
    def half(self) -> float:
        """Half-width of the interval (``nan`` with one seed)."""
        return self.high - self.mean

    def text(self, digits: int = 2) -> str:
        """``mean ± half`` for a table cell; ``(n=1)`` with one seed, a dash with none."""
        if self.n == 0:
            return DASH
        if self.n == 1:
            return f"{self.mean:.{digits}f} (n=1)"
        return f"{self.mean:.{digits}f} ± {self.half:.{digits}f}"


def final_success(run: Run, scenario: str) -> float:
    """Success (0–1) on ``scenario`` after the last task, ``nan`` if the run did not evaluate it."""
    names = run.eval_scenarios
    if scenario not in names:
        return math.nan
    return float(run.success()[-1, names.index(scenario)])


def run_metrics(run: Run) -> dict[str, float]:
    """The run's CL metrics (0–1 scale): as stored in ``results.json``, recomputed where missing."""
    stored = dict(run.data.get("metrics") or {})
    keys = [k for k, _ in CL_COLUMNS]
    # Forgetting and BWT from the matrix itself, so runs written before forgetting became
    # Chaudhry et al.'s (max over earlier rows) are reported by the same definition.
    stored.pop("cl/forgetting", None)
    stored.pop("cl/bwt", None)
    # The loop stores None for an undefined metric, and leaves FWT out without an initial evaluation.
    needed = [k for k in keys if k != "cl/fwt" or (run.data.get("initial") and len(run.tasks) > 1)]
    if all(k in stored for k in needed):
        return {k: float(stored[k]) if isinstance(stored.get(k), (int, float)) else math.nan for k in keys}

    initial = run.data.get("initial") or {}
    R_init = np.asarray(initial["success"], dtype=float) if initial.get("success") is not None else None
    computed = cl_metrics(run.success(), run.tasks, run.eval_scenarios, R_init)
    out = {}
    for k in keys:
        v = stored.get(k)
        if not isinstance(v, (int, float)):
            v = computed.get(k)
        out[k] = float(v) if isinstance(v, (int, float)) else math.nan
    return out


@dataclass
class Row:
    """One method's line of Table 1 (values in %)."""

    method: str
    seeds: list
    success: dict[str, Stat]
    cl: dict[str, Stat]


def table_rows(runs_by_method: dict[str, list[Run]], scenarios: Sequence[str], confidence: float = 0.95) -> list[Row]:
    """Table 1's rows: final success per scenario and the CL metrics, in %, over each method's seeds."""
    rows = []
    for method, runs in runs_by_method.items():
        success = {s: Stat.of([100 * final_success(r, s) for r in runs], confidence) for s in scenarios}
        per_run = [run_metrics(r) for r in runs]
        cl = {k: Stat.of([100 * m[k] for m in per_run], confidence) for k, _ in CL_COLUMNS}
        rows.append(Row(method, [r.seed for r in runs], success, cl))
    return rows


def mean_matrix(runs: Sequence[Run], key: str = "success") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and interval over seeds of a results matrix (runs of one setting and method)."""
    mats = [float_matrix((r.data.get("matrices") or {}).get(key), len(r.tasks), len(r.eval_scenarios)) for r in runs]
    if len(mats) < 2:
        return mats[0], np.full_like(mats[0], np.nan), np.full_like(mats[0], np.nan)
    return t_confidence_interval(np.stack(mats), axis=0)


def iteration_stats(runs: Sequence[Run], confidence: float = 0.95) -> dict[str, dict[int, Stat]]:
    """Fig. 4's data: per method and iteration, the success (%) over seeds."""
    values: dict[str, dict[int, list[float]]] = {}
    for run in runs:
        for it in run.data.get("iterations") or []:
            if isinstance(it, dict) and isinstance(it.get("success"), (int, float)) and "iteration" in it:
                values.setdefault(run.method, {}).setdefault(int(it["iteration"]), []).append(100 * float(it["success"]))
    return {m: {k: Stat.of(v, confidence) for k, v in sorted(its.items())}
            for m, its in sorted(values.items(), key=lambda kv: method_rank(kv[0]))}


def paired_difference(reference: Sequence[Run], other: Sequence[Run], scenarios: Sequence[str],
                      confidence: float = 0.95) -> tuple[list, dict[str, Stat]]:
    """``reference − other`` in final success (%), paired by seed: per scenario and their average.

    A seed counts only where both methods finished it, so the difference holds the seed's shared
    draws (policy initialisation, evaluation episodes) fixed and its interval is the interval of the
    per-seed differences (Student t over the paired seeds).

    Returns:
        The paired seeds, and ``{scenario: Stat, ..., "average": Stat}``.
    """
    ref = {r.seed: r for r in reference}
    oth = {r.seed: r for r in other}
    seeds = sorted(set(ref) & set(oth), key=str)
    out = {}
    for s in scenarios:
        out[s] = Stat.of([100 * (final_success(ref[k], s) - final_success(oth[k], s)) for k in seeds], confidence)
    avg = [100 * (np.nanmean([final_success(ref[k], s) for s in scenarios])
                  - np.nanmean([final_success(oth[k], s) for s in scenarios])) for k in seeds]
    out["average"] = Stat.of(avg, confidence)
    return seeds, out
