"""What a job costs: CPU core-minutes of training and evaluation per run, and what a sweep would take.

Since session 13 every task's ``task_stats`` row carries ``train_cpu_seconds`` and
``eval_cpu_seconds`` (the job's own CPU time, which the load of a shared machine does not change,
unlike the wall time), ``eval_env_steps`` and ``eval_episodes`` (:mod:`mope.continual`). This module
turns them into one record per method and backend, and a sweep plan: ``jobs × core-minutes / cores``.
Runs from before the keys existed, or evaluated in worker processes (whose CPU time the parent does
not see), are counted as "without cost data" and left out of the means.

A case-generalization run's iterations carry their own ``improve_cpu_seconds`` (probe the failure cases, label
them, learn the new task) and ``eval_cpu_seconds`` (:mod:`mope.case_generalization`);
:func:`iteration_cost_markdown` tabulates them per iteration, since they grow with MoPE's columns.
"""

from __future__ import annotations

from typing import Sequence

from mope.report.runs import Run, method_rank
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
    """One record per method of a setting: jobs with and without cost data, the mean ± interval of each
    :func:`run_cost` figure over the jobs that have it (finished runs only), and ``variant``: whether the row is a
    labelled variant of a method (its ``label`` is not its method), which a sweep's sum leaves out."""
    out = []
    for method, runs in runs_by_method.items():
        costs = [c for c in (run_cost(r) for r in runs) if c is not None]
        rec = {"experiment": setting[0], "backend": setting[1], "task_order": setting[2], "method": method,
               "variant": any(r.is_variant for r in runs),
               "jobs": len(costs), "jobs_without_cost": len(runs) - len(costs)}
        for key in ("train_core_min", "eval_core_min", "total_core_min", "eval_steps_per_cpu_s"):
            rec[key] = Stat.of([c[key] for c in costs], confidence)
        out.append(rec)
    return out


def sweep_core_hours(records: Sequence[dict], seeds: int) -> float:
    """Core-hours of ``seeds`` jobs of every method in ``records`` that has cost data, labelled variants left out."""
    return sum(seeds * r["total_core_min"].mean for r in records if r["jobs"] and not r.get("variant")) / 60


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
    (every core busy, one job per core at a time: an estimate from the measured core-minutes; labelled variants
    are listed but left out of the sweep)."""
    lines = ["| method | jobs | training (core-min) | evaluation (core-min) | total (core-min) "
             "| evaluation env steps per CPU s |", "|---|---:|---:|---:|---:|---:|"]
    for r in records:
        extra = f" (+{r['jobs_without_cost']} without cost data)" if r["jobs_without_cost"] else ""
        cells = [r[k].text(1) if r["jobs"] else DASH
                 for k in ("train_core_min", "eval_core_min", "total_core_min", "eval_steps_per_cpu_s")]
        lines.append(f"| {r['method']} | {r['jobs']}{extra} | " + " | ".join(cells) + " |")
    measured = [r for r in records if r["jobs"]]
    counted = [r for r in measured if not r.get("variant")]
    text = "\n".join(lines) + "\n"
    if counted:
        hours = sweep_core_hours(counted, seeds)
        left_out = len(measured) - len(counted)
        variants = f" ({left_out} labelled variant(s) left out)" if left_out else ""
        text += (f"\nCPU time of the job's own process (`time.process_time`, one thread), mean ± {confidence:.0%} "
                 f"interval over jobs. {seeds} seeds of the {len(counted)} method(s) with cost data{variants}: "
                 f"{hours:.1f} core-hours, about {hours / cores:.1f} h of wall time on {cores} cores kept busy.\n")
    return text


def iteration_costs(run: Run) -> list[float] | None:
    """Core-minutes of each case-generalization iteration of ``run``: iteration 0 its evaluation alone (the stream's
    training is the stream run's cost), iteration ``k ≥ 1`` its probe + label + train (``improve_cpu_seconds``) and
    its evaluation. ``None`` when an iteration lacks a key, or for a run without iterations."""
    its = sorted((it for it in run.data.get("iterations") or [] if isinstance(it, dict) and "iteration" in it),
                 key=lambda it: int(it["iteration"]))
    if not its or [int(it["iteration"]) for it in its] != list(range(len(its))):
        return None
    out = []
    for it in its:
        keys = ("eval_cpu_seconds",) if int(it["iteration"]) == 0 else ("improve_cpu_seconds", "eval_cpu_seconds")
        if any(not isinstance(it.get(k), (int, float)) for k in keys):
            return None
        out.append(sum(float(it[k]) for k in keys) / 60)
    return out


def iteration_cost_markdown(runs: Sequence[Run], seeds: int = 3, cores: int = 2, confidence: float = 0.95) -> str:
    """Per method, the core-minutes of each case-generalization iteration (mean ± interval over the runs that
    reached it; a cell over fewer runs than its row says how many, one run's cell by its own ``(n=1)``) and of a
    whole run's iterations (over the runs that finished them all, the most any run reached), with what ``seeds``
    seeds of every method would take on ``cores`` cores (labelled variants, whose ``label`` is not their method,
    are listed but left out of that sum). Empty when no run has the keys."""
    by_method: dict[str, list[list[float]]] = {}
    variants = {run.method for run in runs if run.is_variant}
    for run in runs:
        c = iteration_costs(run)
        if c is not None:
            by_method.setdefault(run.method, []).append(c)
    if not by_method:
        return ""
    n_it = max(len(c) for cs in by_method.values() for c in cs)
    lines = ["| method | runs | " + " | ".join(f"iteration {k}" for k in range(n_it)) + " | all iterations |",
             "|---|---:|" + "---:|" * (n_it + 1)]
    total_h = 0.0
    for method, cs in sorted(by_method.items(), key=lambda kv: method_rank(kv[0])):
        cells = []
        for k in range(n_it):
            stat = Stat.of([c[k] for c in cs if len(c) > k], confidence)
            cells.append(DASH if not stat.n else stat.text(1) + (f" (n={stat.n})" if 1 < stat.n < len(cs) else ""))
        whole = Stat.of([sum(c) for c in cs if len(c) == n_it], confidence)
        cells.append(whole.text(1) if whole.n else DASH)
        if whole.n and method not in variants:
            total_h += seeds * whole.mean / 60
        lines.append(f"| {method} | {len(cs)} | " + " | ".join(cells) + " |")
    return ("\n".join(lines) + "\n\nCPU time of the job's own process (`time.process_time`, one thread), core-minutes, mean "
            f"± {confidence:.0%} interval over runs; (n=k): k runs reached that iteration. Iteration 0 is the stream "
            "policy's evaluation (the stream's own training is the stream section's cost); iterations 1 on add the "
            "probe of failure cases, their labels and the new task's training. "
            f"{seeds} seeds of each method with all iterations (variants left out): {total_h:.1f} core-hours, "
            f"about {total_h / cores:.1f} h of wall time on {cores} cores kept busy, beside the streams.\n")
