"""What a job costs: CPU core-minutes of training and evaluation per run, and what a sweep would take.

Since session 13 every task's ``task_stats`` row carries ``train_cpu_seconds`` and
``eval_cpu_seconds`` (the job's own CPU time, which the load of a shared machine does not change,
unlike the wall time), ``eval_env_steps`` and ``eval_episodes`` (:mod:`mope.continual`). This module
turns them into one record per method and backend, and a sweep plan: ``jobs × core-minutes / cores``.
Runs from before the keys existed, or evaluated in worker processes (whose CPU time the parent does
not see), are counted as "without cost data" and left out of the means.
"""

from __future__ import annotations

from typing import Sequence

from mope.report.runs import Run
from mope.report.stats import DASH, Stat

#: The per-task keys a run's cost is read from.
COST_KEYS = ("train_cpu_seconds", "eval_cpu_seconds", "initial_eval_cpu_seconds", "eval_env_steps",
             "initial_eval_env_steps")


def run_cost(run: Run) -> dict[str, float] | None:
    """The job's core-minutes (training, evaluation, total) and evaluation env steps per CPU second.

    Returns ``None`` when a finished task lacks the CPU keys or when evaluation ran in worker
    processes (``identity.continual.eval.num_workers > 0``). Tasks read from another run's
    checkpoint (``trained_from`` in their row) count no training: their row's training seconds are
    the source run's.
    """
    stats = (run.data.get("task_stats") or [])[: run.tasks_done]
    evaluation = ((run.data.get("identity") or {}).get("continual") or {}).get("eval") or {}
    workers = int(evaluation.get("num_workers", 0) or 0) if isinstance(evaluation, dict) else 0
    if not stats or workers > 0 or any("train_cpu_seconds" not in s and "trained_from" not in s for s in stats):
        return None
    total = {k: sum(float(s.get(k, 0.0)) for s in stats) for k in COST_KEYS}
    # A task whose weights came from another run (continual.trained_from) cost this job no training.
    total["train_cpu_seconds"] = sum(float(s["train_cpu_seconds"]) for s in stats if "trained_from" not in s)
    eval_cpu = total["eval_cpu_seconds"] + total["initial_eval_cpu_seconds"]
    steps = total["eval_env_steps"] + total["initial_eval_env_steps"]
    return {"train_core_min": total["train_cpu_seconds"] / 60, "eval_core_min": eval_cpu / 60,
            "total_core_min": (total["train_cpu_seconds"] + eval_cpu) / 60,
            "eval_steps_per_cpu_s": steps / eval_cpu if eval_cpu > 0 else float("nan"), "tasks": float(len(stats))}


def cost_records(setting: tuple[str, str, str], runs_by_method: dict[str, list[Run]],
                 confidence: float = 0.95) -> list[dict]:
    """One record per method of a setting: jobs with and without cost data, and the mean ± interval
    of each :func:`run_cost` figure over the jobs that have it (finished runs only)."""
    out = []
    for method, runs in runs_by_method.items():
        costs = [c for c in (run_cost(r) for r in runs) if c is not None]
        rec = {"experiment": setting[0], "backend": setting[1], "task_order": setting[2], "method": method,
               "jobs": len(costs), "jobs_without_cost": len(runs) - len(costs)}
        for key in ("train_core_min", "eval_core_min", "total_core_min", "eval_steps_per_cpu_s"):
            rec[key] = Stat.of([c[key] for c in costs], confidence)
        out.append(rec)
    return out


def sweep_core_hours(records: Sequence[dict], seeds: int) -> float:
    """Core-hours of ``seeds`` jobs of every method in ``records`` that has cost data."""
    return sum(seeds * r["total_core_min"].mean for r in records if r["jobs"]) / 60


def cost_csv_rows(records: Sequence[dict]) -> list[dict]:
    """The cost records as flat CSV records (mean and interval bounds; empty where undefined)."""
    def num(x: float) -> str:
        return "" if x != x else f"{x:.4f}"

    out = []
    for r in records:
        flat = {k: v for k, v in r.items() if not isinstance(v, Stat)}
        for k, v in r.items():
            if isinstance(v, Stat):
                flat.update({f"{k}_mean": num(v.mean), f"{k}_ci_low": num(v.low), f"{k}_ci_high": num(v.high)})
        out.append(flat)
    return out


def cost_markdown(records: Sequence[dict], seeds: int = 5, cores: int = 2, confidence: float = 0.95) -> str:
    """The cost table, and the wall time of a ``seeds``-seed sweep of its methods on ``cores`` cores
    (every core busy, one job per core at a time: an estimate from the measured core-minutes)."""
    lines = ["| method | jobs | training (core-min) | evaluation (core-min) | total (core-min) "
             "| evaluation env steps per CPU s |", "|---|---:|---:|---:|---:|---:|"]
    for r in records:
        extra = f" (+{r['jobs_without_cost']} without cost data)" if r["jobs_without_cost"] else ""
        cells = [r[k].text(1) if r["jobs"] else DASH
                 for k in ("train_core_min", "eval_core_min", "total_core_min", "eval_steps_per_cpu_s")]
        lines.append(f"| {r['method']} | {r['jobs']}{extra} | " + " | ".join(cells) + " |")
    measured = [r for r in records if r["jobs"]]
    text = "\n".join(lines) + "\n"
    if measured:
        hours = sweep_core_hours(measured, seeds)
        text += (f"\nCPU time of the job's own process (`time.process_time`, one thread), mean ± {confidence:.0%} "
                 f"interval over jobs. {seeds} seeds of the {len(measured)} method(s) with cost data: {hours:.1f} core-hours, "
                 f"about {hours / cores:.1f} h of wall time on {cores} cores kept busy.\n")
    return text
