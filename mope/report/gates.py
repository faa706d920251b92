"""The gates of mixture methods: per phase ("after task t") and scenario, how the gate weighs each expert.

:func:`gate_phases` is Fig. 6's data, :func:`gate_records` the rows of ``gates.csv`` (with routing
accuracy and the own-expert share from the recorded argmax shares) and :func:`routing_markdown` the
routing table after the last task.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from mope.report.runs import Run
from mope.report.stats import DASH


def gate_phases(runs: Sequence[Run], scenarios: Sequence[str]) -> list[dict]:
    """Per phase ("after task t"): mean gate weight of each expert and mean gate entropy per scenario.

    Returns:
        ``[{"after_task": t, "weights": {scenario: [K]}, "entropy": {scenario: float}}]``, phases in order.
    """
    phases: dict[int, dict[str, list]] = {}
    for run in runs:
        for s, entries in (run.data.get("gates") or {}).items():
            if s not in scenarios:
                continue
            for e in entries or []:
                phases.setdefault(int(e["after_task"]), {}).setdefault(s, []).append(e)
    out = []
    for t in sorted(phases):
        weights, entropy = {}, {}
        for s in scenarios:
            entries = phases[t].get(s, [])
            if not entries:
                continue
            K = max(len(e["weights"]) for e in entries)
            W = np.array([list(e["weights"]) + [0.0] * (K - len(e["weights"])) for e in entries], dtype=float)
            weights[s] = W.mean(0).tolist()
            entropy[s] = float(np.mean([e["entropy"] for e in entries]))
        out.append({"after_task": t, "weights": weights, "entropy": entropy})
    return out


def routing_accuracy(argmax_share: Sequence[float] | None, task_index: int | None) -> float:
    """Share of a scenario's states whose argmax expert was trained on that scenario's task or later
    (``nan`` where the run did not record argmax shares or the scenario is not a task)."""
    if not argmax_share or task_index is None or task_index >= len(argmax_share):
        return math.nan
    return float(np.sum(argmax_share[task_index:]))


def own_expert_share(argmax_share: Sequence[float] | None, task_index: int | None) -> float:
    """Share of a scenario's states routed (argmax) to the very expert added for its task: stricter
    than :func:`routing_accuracy`, which also counts every later expert as right."""
    if not argmax_share or task_index is None or task_index >= len(argmax_share):
        return math.nan
    return float(argmax_share[task_index])


def gate_records(method: str, runs: Sequence[Run], scenarios: Sequence[str], tasks: Sequence[str]) -> list[dict]:
    """``gates.csv``'s rows: per phase, scenario and expert, the mean over seeds of the gate weight,
    the gate entropy, the routing accuracy and the own-expert share (the last two from the share of
    evaluation steps on which each expert had the largest weight)."""
    cells: dict[tuple[int, str], list[dict]] = {}
    for run in runs:
        for s, entries in (run.data.get("gates") or {}).items():
            if s in scenarios:
                for e in entries or []:
                    cells.setdefault((int(e["after_task"]), s), []).append(e)
    records = []
    for (t, s), entries in sorted(cells.items(), key=lambda kv: (kv[0][0], list(scenarios).index(kv[0][1]))):
        j = list(tasks).index(s) if s in tasks else None
        K = max(len(e["weights"]) for e in entries)
        W = np.array([list(e["weights"]) + [0.0] * (K - len(e["weights"])) for e in entries], dtype=float)
        shares = [e.get("argmax_share") for e in entries]
        acc = [routing_accuracy(a, j) for a in shares]
        own = [own_expert_share(a, j) for a in shares]
        entropy = float(np.mean([e["entropy"] for e in entries]))
        mean_or_nan = lambda v: float(np.nanmean(v)) if not all(math.isnan(x) for x in v) else math.nan  # noqa: E731
        for k in range(K):
            records.append({"method": method, "phase": t, "phase_task": tasks[t] if t < len(tasks) else str(t),
                            "scenario": s, "expert": k, "weight": float(W[:, k].mean()), "entropy": entropy,
                            "routing_accuracy": mean_or_nan(acc), "own_expert_share": mean_or_nan(own),
                            "seeds": len(entries)})
    return records


def routing_markdown(records: Sequence[dict], tasks: Sequence[str]) -> str:
    """After the last task: per method and scenario, the gate weight of each expert, entropy and routing."""
    last = len(tasks) - 1
    rows = [r for r in records if r["phase"] == last]
    if not rows:
        return "No gate statistics after the last task.\n"
    K = max(r["expert"] for r in rows) + 1
    head = ["method", "scenario", *(f"w{k}" for k in range(K)), "entropy", "routing acc.", "own expert"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    seen: dict[tuple[str, str], dict] = {}
    for r in rows:
        seen.setdefault((r["method"], r["scenario"]), {"w": [math.nan] * K, **r})["w"][r["expert"]] = r["weight"]
    fmt = lambda x: DASH if isinstance(x, float) and math.isnan(x) else f"{x:.3f}"  # noqa: E731
    for (m, sc), r in seen.items():
        lines.append("| " + " | ".join([m, sc, *(fmt(w) for w in r["w"]), fmt(r["entropy"]),
                                        fmt(r["routing_accuracy"]), fmt(r["own_expert_share"])]) + " |")
    return "\n".join(lines) + "\n"


def bandit_head_records(method: str, runs: Sequence[Run], tasks: Sequence[str], window: int = 10) -> list[dict]:
    """OWL after the last task: per scenario, how often the scenario's own head drove an episode,
    over all final episodes, over the first ``window``, over the last ``window`` and over the last
    quarter of the episodes (mean over the seeds whose ``episodes_task_<T-1>.json`` records a
    ``head``), success on own-head episodes against the others, and success over the last quarter
    (where a bandit has settled, if it does). A bandit that settles shows a last-window share near 1."""
    tasks = list(tasks)
    cells: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for run in runs:
        for s, rows in (run.episode_records(len(tasks) - 1) or {}).items():
            if s not in tasks or not rows or any("head" not in r for r in rows):
                continue  # not a task, or a method whose episodes record no head
            own = np.array([int(r["head"]) == tasks.index(s) for r in rows])
            ok = np.array([bool(r.get("success")) for r in rows])
            cells.setdefault(s, []).append((own, ok))
    mean = lambda v: float(np.mean(v)) if len(v) else math.nan  # noqa: E731
    records = []
    for s in [t for t in tasks if t in cells]:
        seeds = cells[s]
        records.append({
            "method": method, "scenario": s, "seeds": len(seeds), "episodes": int(np.mean([len(o) for o, _ in seeds])),
            "own_head_share": mean([o.mean() for o, _ in seeds]),
            "own_head_first": mean([o[:window].mean() for o, _ in seeds]),
            "own_head_last": mean([o[-window:].mean() for o, _ in seeds]),
            "own_head_last_quarter": mean([o[-max(1, len(o) // 4):].mean() for o, _ in seeds]),
            "success_last_quarter": mean([k[-max(1, len(k) // 4):].mean() for _, k in seeds]),
            "success_own_head": mean(np.concatenate([k[o] for o, k in seeds])),
            "success_other_heads": mean(np.concatenate([k[~o] for o, k in seeds])),
        })
    return records


def bandit_markdown(records: Sequence[dict], window: int = 10) -> str:
    """The table of :func:`bandit_head_records`."""
    fmt = lambda x: DASH if isinstance(x, float) and math.isnan(x) else f"{x:.2f}"  # noqa: E731
    lines = [f"| method | scenario | seeds | episodes | own head, all | own head, first {window} | "
             f"own head, last {window} | own head, last quarter | success with own head | success with another | "
             f"success, last quarter |", "|" + "---|" * 11]
    for r in records:
        lines.append(f"| {r['method']} | {r['scenario']} | {r['seeds']} | {r['episodes']} | {fmt(r['own_head_share'])} | "
                     f"{fmt(r['own_head_first'])} | {fmt(r['own_head_last'])} | {fmt(r['own_head_last_quarter'])} | "
                     f"{fmt(r['success_own_head'])} | {fmt(r['success_other_heads'])} | {fmt(r['success_last_quarter'])} |")
    return "\n".join(lines) + "\n"
