"""``python -m mope.report <folder> [--out DIR]``: the paper's tables and figures from finished runs.

Finds every ``results.json`` under ``folder`` (any depth: a sweep folder, an experiment's
``runs/continual/<experiment>``, or all of ``runs/``), groups the runs by
(experiment, backend, task order, method) and writes into ``--out`` (default ``<folder>/report``):

- ``table1.md`` / ``table1.csv``: per method, the final success on every evaluation scenario
  (mean ± 95 % Student-t interval over seeds, beside the paper's Table 1), forgetting, BWT, FWT;
- ``fig3_<setting>.png``: final success per scenario and method, with interval bars;
- ``success_matrices_<setting>.png``: every method's success matrix ``R[t, j]``, mean over seeds;
- ``fig5_<setting>.png``: MoPE against PEN, success on each scenario after each task;
- ``fig6_<setting>.png``: MoPE's mean gate weight of each expert, per phase and scenario, and the
  gate entropy;
- ``gates.csv``: per method with a gate, phase, scenario and expert: mean gate weight, gate entropy,
  routing accuracy and own-expert share (see :func:`gate_records`); ``report.md`` adds the routing
  after the last task and R[j, j] against R[T−1, j] for MoPE and PEN;
- ``fig4_<experiment>_<backend>.png``: success per case-generalization iteration, for runs whose
  results hold an ``iterations`` list (``[{"iteration": k, "success": float, ...}]``);
- ``imitation_ceiling.md``: for ``+experiment=imitation_ceiling`` runs, each shipped expert's
  held-out success beside one-task and joint behaviour cloning (:func:`ceiling_markdown`);
- ``report.md``: all of it in one page, with the runs that are not finished.

Unfinished runs (``complete: false`` or missing matrix rows) are listed, never averaged in. The
report only reads run folders; it writes only into ``--out``, each file through a temporary
sibling and a rename.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from mope.io import atomic_write
from mope.metrics import t_confidence_interval

FORMAT = "mope-continual-v1"
RESULTS = "results.json"
#: The paper's Table 1 (final success, %, MetaDrive, stream intersection → circular → roundabout).
PAPER_TABLE1: dict[str, dict[str, float]] = {
    "er": {"intersection": 89.56, "circular": 99.01, "roundabout": 79.43},
    "ewc": {"intersection": 95.56, "circular": 93.04, "roundabout": 15.49},
    "owl": {"intersection": 96.84, "circular": 98.7, "roundabout": 55.49},
    "mope": {"intersection": 96.44, "circular": 99.43, "roundabout": 84.17},
}
PAPER_SCENARIOS = ("intersection", "circular", "roundabout")
#: Row order of the tables and figures (methods not listed follow, sorted).
METHOD_ORDER = ("finetune", "joint", "er", "ewc", "owl", "owl (oracle)", "pen", "mope")
#: Per-run metrics of the table: (results.json key, column title).
CL_COLUMNS = (("cl/final_success", "average"), ("cl/forgetting", "forgetting"), ("cl/bwt", "BWT"),
              ("cl/fwt", "FWT"))
DASH = "—"


# ----------------------------------------------------------------------------------- the runs
@dataclass
class Run:
    """One ``results.json``: a continual run (finished or not) and/or case-generalization iterations."""

    path: Path
    data: dict

    @property
    def setting(self) -> tuple[str, str, str]:
        """(experiment, backend, task order): runs of one setting share a table."""
        d = self.data
        return str(d.get("experiment", "default")), str(d.get("backend", "?")), str(d.get("task_order", "custom"))

    @property
    def method(self) -> str:
        """The method's name; OWL's oracle-head reference row is ``owl (oracle)``."""
        name = str(self.data.get("label") or self.data.get("method", "?"))
        ident = (self.data.get("identity") or {}).get("method") or {}
        oracle = ident.get("head_selection") == "oracle" and "oracle" not in name
        return f"{name} (oracle)" if oracle else name

    @property
    def seed(self) -> Any:
        return self.data.get("seed")

    @property
    def tasks(self) -> list[str]:
        return list(self.data.get("tasks") or [])

    @property
    def eval_scenarios(self) -> list[str]:
        return list(self.data.get("eval_scenarios") or [])

    def success(self) -> np.ndarray:
        """``R[t, j]`` as floats (``nan`` where a row is missing)."""
        return _float_matrix((self.data.get("matrices") or {}).get("success"), len(self.tasks), len(self.eval_scenarios))

    @property
    def tasks_done(self) -> int:
        """Leading rows of the success matrix with every entry present."""
        done = 0
        for row in self.success():
            if np.isnan(row).any():
                break
            done += 1
        return done

    @property
    def is_continual(self) -> bool:
        return self.data.get("format") == FORMAT

    @property
    def finished(self) -> bool:
        return self.unfinished_reason is None

    @property
    def unfinished_reason(self) -> str | None:
        """Why the run does not count yet (``None``: it is finished)."""
        if not self.tasks:
            return "no tasks listed"
        if self.tasks_done < len(self.tasks):
            return f"{self.tasks_done}/{len(self.tasks)} tasks done"
        if self.data.get("complete") is not True:
            return f"{self.tasks_done}/{len(self.tasks)} tasks done, but not marked complete"
        return None


@dataclass
class Collection:
    """What :func:`find_runs` found under a folder."""

    finished: list[Run] = field(default_factory=list)
    unfinished: list[Run] = field(default_factory=list)
    #: Runs with an ``iterations`` list (Fig. 4), finished or not.
    iterations: list[Run] = field(default_factory=list)
    #: (path, why) of results files that could not be used.
    skipped: list[tuple[Path, str]] = field(default_factory=list)
    #: Run folders the loop has started (``checkpoints/``) that have no results.json yet.
    started: list[Path] = field(default_factory=list)


def _float_matrix(rows, T: int, J: int) -> np.ndarray:
    out = np.full((T, J), np.nan)
    for t, row in enumerate(rows or []):
        if t >= T or row is None:
            continue
        for j, x in enumerate(row[:J]):
            if isinstance(x, (int, float)) and not isinstance(x, bool):
                out[t, j] = float(x)
    return out


def find_runs(folder: str | Path, exclude: Iterable[str | Path] = ()) -> Collection:
    """Reads every ``results.json`` under ``folder``; never raises for a broken or half-written run.

    Args:
        folder: where to search, recursively.
        exclude: folders to leave out (the report's own output folder).

    Returns:
        The runs, sorted by setting, method and seed; duplicates of a (setting, method, seed)
        after the first are skipped.
    """
    folder = Path(folder)
    excluded = [Path(e).resolve() for e in exclude]
    found = Collection()
    seen: dict[tuple, Path] = {}
    for path in sorted(folder.rglob(RESULTS)):
        if any(path.resolve().is_relative_to(e) for e in excluded):
            continue
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            found.skipped.append((path, f"not readable as JSON ({exc})"))
            continue
        if not isinstance(data, dict):
            found.skipped.append((path, "not a JSON object"))
            continue
        run = Run(path, data)
        has_iterations = isinstance(data.get("iterations"), list) and bool(data["iterations"])
        if has_iterations:
            found.iterations.append(run)
        if not run.is_continual:
            if not has_iterations:
                found.skipped.append((path, f"format {data.get('format')!r}, not {FORMAT!r}"))
            continue
        if not run.finished:
            found.unfinished.append(run)
            continue
        key = (*run.setting, run.method, run.seed)
        if key in seen:
            found.skipped.append((path, f"same experiment/backend/order/method/seed as {seen[key]}"))
            continue
        seen[key] = path
        found.finished.append(run)
    for ckpt in sorted(folder.rglob("checkpoints")):
        if ckpt.is_dir() and not (ckpt.parent / RESULTS).exists() and not any(
                ckpt.resolve().is_relative_to(e) for e in excluded):
            found.started.append(ckpt.parent)
    found.finished.sort(key=lambda r: (r.setting, method_rank(r.method), str(r.seed)))
    return found


def method_rank(method: str) -> tuple[int, str]:
    """Sort key: the paper's method order, then the rest by name."""
    return (METHOD_ORDER.index(method), "") if method in METHOD_ORDER else (len(METHOD_ORDER), method)


def group_by_setting(runs: Sequence[Run]) -> dict[tuple[str, str, str], dict[str, list[Run]]]:
    """``{(experiment, backend, order): {method: [runs over seeds]}}``, in method order."""
    out: dict[tuple[str, str, str], dict[str, list[Run]]] = {}
    for run in runs:
        out.setdefault(run.setting, {}).setdefault(run.method, []).append(run)
    return {s: dict(sorted(m.items(), key=lambda kv: method_rank(kv[0]))) for s, m in sorted(out.items())}


def scenarios_of(runs_by_method: dict[str, list[Run]]) -> list[str]:
    """The evaluation scenarios of a setting, in the order the runs list them."""
    names: list[str] = []
    for runs in runs_by_method.values():
        for run in runs:
            names += [n for n in run.eval_scenarios if n not in names]
    return names


# -------------------------------------------------------------------------------- statistics
@dataclass
class Stat:
    """Mean and confidence interval of one quantity over seeds (``nan`` interval for one seed)."""

    mean: float
    low: float
    high: float
    n: int

    @classmethod
    def of(cls, values: Sequence[float], confidence: float = 0.95) -> "Stat":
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
    from mope.continual import cl_metrics  # the loop's own definitions (imports torch: only when needed)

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
    mats = [_float_matrix((r.data.get("matrices") or {}).get(key), len(r.tasks), len(r.eval_scenarios)) for r in runs]
    if len(mats) < 2:
        return mats[0], np.full_like(mats[0], np.nan), np.full_like(mats[0], np.nan)
    return t_confidence_interval(np.stack(mats), axis=0)


# ---------------------------------------------------------------------------------- the table
def setting_title(setting: tuple[str, str, str], tasks: Sequence[str]) -> str:
    experiment, backend, order = setting
    return f"{experiment} · {backend} · {order} ({' → '.join(tasks)})"


def slug(*parts: str) -> str:
    """A file-name-safe join of ``parts``."""
    return "_".join(re.sub(r"[^A-Za-z0-9_.=-]+", "-", p).strip("-") for p in parts)


def paper_value(method: str, scenario: str) -> float | None:
    return PAPER_TABLE1.get(method, {}).get(scenario)


def table_markdown(rows: Sequence[Row], scenarios: Sequence[str], confidence: float = 0.95,
                   paper_setting: bool = True) -> str:
    """Table 1 as Markdown: ours (mean ± half-width) beside the paper's number for each scenario.

    Args:
        paper_setting: whether the runs are the paper's (MetaDrive, its task order); if not, the
            note says that the paper's numbers are a reference only.
    """
    head = ["method", "seeds"]
    for s in scenarios:
        head += [s, "paper"] if s in PAPER_SCENARIOS else [s]
    head += [title for _, title in CL_COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    for row in rows:
        cells = [row.method, str(len(row.seeds))]
        for s in scenarios:
            cells.append(row.success[s].text())
            if s in PAPER_SCENARIOS:
                p = paper_value(row.method, s)
                cells.append(DASH if p is None else f"{p:.2f}")
        cells += [row.cl[k].text() for k, _ in CL_COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    note = (f"Final success (%) after the last task on each evaluation scenario: mean ± half-width of the "
            f"{confidence:.0%} Student-t interval over seeds ((n=1): one seed, no interval). `paper`: Table 1 of "
            "the paper (MetaDrive, stream intersection → circular → roundabout). `average`: final success averaged "
            "over the task scenarios; forgetting, BWT and FWT in percentage points (FWT: GEM's, against the "
            "untrained policy).")
    if not paper_setting:
        note += " This setting (backend or task order) is not the paper's: its numbers are a reference only."
    return "\n".join(lines) + "\n\n" + note + "\n"


def table_csv_rows(setting: tuple[str, str, str], rows: Sequence[Row], scenarios: Sequence[str],
                   confidence: float = 0.95) -> list[dict]:
    """Table 1 as flat records (values in %, interval bounds at ``confidence``; empty where undefined)."""

    def num(x: float | None) -> str:
        return "" if x is None or not np.isfinite(x) else f"{x:.4f}"

    out = []
    for row in rows:
        rec = {"experiment": setting[0], "backend": setting[1], "task_order": setting[2], "method": row.method,
               "n_seeds": len(row.seeds), "seeds": " ".join(map(str, row.seeds)), "unit": "percent",
               "confidence": confidence}
        for s in scenarios:
            st = row.success[s]
            rec.update({f"{s}_mean": num(st.mean), f"{s}_ci_low": num(st.low), f"{s}_ci_high": num(st.high),
                        f"{s}_paper": num(paper_value(row.method, s))})
        for k, title in CL_COLUMNS:
            st, name = row.cl[k], k.split("/")[1]
            rec.update({f"{name}_mean": num(st.mean), f"{name}_ci_low": num(st.low), f"{name}_ci_high": num(st.high)})
        out.append(rec)
    return out


def _csv_text(records: Sequence[dict]) -> str:
    fields: list[str] = []
    for rec in records:
        fields += [k for k in rec if k not in fields]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, restval="")
    w.writeheader()
    w.writerows(records)
    return buf.getvalue()


# -------------------------------------------------------------------------------- the figures
def _figure(width: float, height: float):
    # A bare Figure renders through Agg on savefig: no pyplot, no global backend state.
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), layout="constrained")


def label_axes(ax, xlabel: str, ylabel: str, ylim: tuple[float, float]) -> None:
    """The axis labels, limits and light grid every mope figure uses."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_ylim(*ylim)
    ax.grid(alpha=0.3)


def _colors(n: int) -> list:
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return [cmap(k % 10) for k in range(n)]


def _err(stats: Sequence[Stat]) -> np.ndarray:
    return np.array([0.0 if not np.isfinite(s.half) else s.half for s in stats])


def plot_final_success(rows: Sequence[Row], scenarios: Sequence[str], title: str):
    """Fig. 3: final success per scenario, one bar per method, interval bars."""
    fig = _figure(max(6.0, 1.2 + 0.5 * len(rows) * len(scenarios)), 3.8)
    ax = fig.add_subplot()
    width = 0.8 / max(1, len(rows))
    x = np.arange(len(scenarios))
    for k, (row, color) in enumerate(zip(rows, _colors(len(rows)))):
        stats = [row.success[s] for s in scenarios]
        ax.bar(x + (k - (len(rows) - 1) / 2) * width, [s.mean for s in stats], width, yerr=_err(stats),
               capsize=3, color=color, label=f"{row.method} (n={len(row.seeds)})")
    ax.set_xticks(x, scenarios)
    ax.set_ylabel("final success (%)")
    ax.set_ylim(0, 105)
    ax.set_title(f"Fig. 3: final success\n{title}", fontsize=9)
    fig.legend(fontsize=7, loc="outside right upper")
    ax.grid(axis="y", alpha=0.3)
    return fig


def plot_success_matrices(runs_by_method: dict[str, list[Run]], scenarios: Sequence[str], title: str):
    """Every method's success matrix ``R[t, j]`` (mean over seeds) as an annotated heatmap."""
    methods = list(runs_by_method)
    cols = min(4, len(methods))
    nrows = math.ceil(len(methods) / cols)
    fig = _figure(3.2 * cols, 2.8 * nrows + 0.4)
    for k, method in enumerate(methods):
        runs = runs_by_method[method]
        mean, _, _ = mean_matrix(runs)
        names = runs[0].eval_scenarios
        M = np.full((mean.shape[0], len(scenarios)), np.nan)
        for j, s in enumerate(scenarios):
            if s in names:
                M[:, j] = mean[:, names.index(s)]
        ax = fig.add_subplot(nrows, cols, k + 1)
        ax.imshow(M, vmin=0, vmax=1, cmap="viridis", aspect="auto")
        for (t, j), v in np.ndenumerate(M):
            if np.isfinite(v):
                ax.text(j, t, f"{v:.2f}", ha="center", va="center", fontsize=8, color="white" if v < 0.6 else "black")
        ax.set_xticks(range(len(scenarios)), scenarios, fontsize=7)
        ax.set_yticks(range(M.shape[0]), [f"after {t}: {n}" for t, n in enumerate(runs[0].tasks)], fontsize=7)
        ax.set_title(f"{method} (n={len(runs)})", fontsize=9)
    fig.suptitle(f"success R[t, j], mean over seeds\n{title}", fontsize=9)
    return fig


def plot_mope_vs_pen(runs_by_method: dict[str, list[Run]], scenarios: Sequence[str], title: str,
                     methods: Sequence[str] = ("mope", "pen"), confidence: float = 0.95):
    """Fig. 5: success on each scenario after each task, MoPE against PEN, interval bars."""
    fig = _figure(3.0 * len(scenarios), 3.2)
    tasks = runs_by_method[methods[0]][0].tasks
    for j, s in enumerate(scenarios):
        ax = fig.add_subplot(1, len(scenarios), j + 1)
        for method, color in zip(methods, _colors(len(methods))):
            runs = runs_by_method[method]
            stats = []
            for t in range(len(tasks)):
                vals = [100 * r.success()[t, r.eval_scenarios.index(s)] for r in runs if s in r.eval_scenarios]
                stats.append(Stat.of(vals, confidence))
            ax.errorbar(range(len(tasks)), [st.mean for st in stats], yerr=_err(stats), marker="o", capsize=3,
                        color=color, label=f"{method} (n={len(runs)})")
        ax.set_xticks(range(len(tasks)), [f"{t}: {n}" for t, n in enumerate(tasks)], fontsize=7)
        ax.set_xlabel("after task", fontsize=8)
        ax.set_ylim(-2, 102)
        ax.set_title(s, fontsize=9)
        ax.grid(alpha=0.3)
        if j == 0:
            ax.set_ylabel("success (%)")
            fig.legend(fontsize=7, loc="outside right upper")
    fig.suptitle(f"Fig. 5: MoPE vs PEN, success after each task\n{title}", fontsize=9)
    return fig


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


def forgetting_markdown(runs_by_method: dict[str, list[Run]], tasks: Sequence[str], scenarios: Sequence[str],
                        methods: Sequence[str] = ("mope", "pen"), confidence: float = 0.95) -> str:
    """R[j, j] (right after task j) against R[T−1, j] (after the last task), in %, mean ± interval."""
    lines = ["| method | scenario | R[j, j] | R[T−1, j] | R[T−1, j] − R[j, j] |", "|---|---|---|---|---|"]
    for m in methods:
        for j, s in enumerate(tasks):
            if m not in runs_by_method or s not in scenarios:
                continue
            pairs = []
            for r in runs_by_method[m]:
                R = r.success()
                col = r.eval_scenarios.index(s)
                pairs.append((100 * R[j, col], 100 * R[-1, col]))
            a, b = Stat.of([p[0] for p in pairs], confidence), Stat.of([p[1] for p in pairs], confidence)
            d = Stat.of([p[1] - p[0] for p in pairs], confidence)
            lines.append(f"| {m} | {s} | {a.text(1)} | {b.text(1)} | {d.text(1)} |")
    return "\n".join(lines) + "\n"


#: The repository's shipped experts (``experts/<backend>/<scenario>/eval.json``).
SHIPPED_EXPERTS = Path(__file__).resolve().parents[1] / "experts"


def expert_eval(backend: str, scenario: str, root: Path = SHIPPED_EXPERTS) -> dict | None:
    """The shipped expert's ``eval.json`` (``None`` where there is none)."""
    path = Path(root) / backend / scenario / "eval.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def ceiling_markdown(runs: Sequence[Run], confidence: float = 0.95, experts_root: Path = SHIPPED_EXPERTS) -> str:
    """The imitation ceiling (``+experiment=imitation_ceiling``): per backend and scenario, the shipped
    expert's held-out success beside one-task BC (runs whose stream is that scenario alone) and joint
    BC (the last row of runs on a stream of several scenarios), with their ratios to the expert."""
    lines = []
    for backend in sorted({r.setting[1] for r in runs}):
        mine = [r for r in runs if r.setting[1] == backend]
        scenarios = list(dict.fromkeys(s for r in mine for s in r.tasks))
        lines += [f"**{backend}**", "",
                  "| scenario | expert (episodes, seeds) | one-task BC | one-task / expert | joint BC | joint / expert |",
                  "|---|---|---|---:|---|---:|"]
        for s in scenarios:
            one = Stat.of([100 * final_success(r, s) for r in mine if r.tasks == [s]], confidence)
            joint = Stat.of([100 * final_success(r, s) for r in mine if len(r.tasks) > 1 and s in r.tasks], confidence)
            ev = expert_eval(backend, s, experts_root)
            if ev is None:
                expert_txt, ratio = DASH, lambda st: DASH  # noqa: E731
            else:
                e = 100 * float(ev["success"])
                seeds = ev.get("eval_seeds")
                expert_txt = f"{e:.1f} ({ev.get('episodes', '?')}, {seeds[0]}–{seeds[1] - 1})" if seeds else f"{e:.1f}"
                ratio = lambda st, e=e: DASH if st.n == 0 or e == 0 else f"{st.mean / e:.2f}"  # noqa: E731
            lines.append(f"| {s} | {expert_txt} | {one.text(1)} | {ratio(one)} | {joint.text(1)} | {ratio(joint)} |")
        episodes = sorted({int(r.data.get("final_eval_episodes") or r.data.get("eval_episodes") or 0) for r in mine})
        offsets = sorted({int(r.data.get("eval_offset") or 0) for r in mine})
        lines += ["", f"BC: mean ± {int(confidence * 100)} % interval over seeds, {episodes} final episodes per cell "
                      f"from held-out seed offset {offsets}.", ""]
    return "\n".join(lines) + "\n"


def plot_gates(runs: Sequence[Run], scenarios: Sequence[str], title: str):
    """Fig. 6: per phase, stacked mean gate weights of the experts on each scenario, and the gate entropy."""
    phases = gate_phases(runs, scenarios)
    tasks = runs[0].tasks
    K = max((len(w) for p in phases for w in p["weights"].values()), default=1)
    colors = _colors(K)
    fig = _figure(2.5 + 3.0 * len(phases), 3.6)
    axes = []
    for p_idx, phase in enumerate(phases):
        ax = fig.add_subplot(1, len(phases), p_idx + 1, sharey=axes[0] if axes else None)
        axes.append(ax)
        names = [s for s in scenarios if s in phase["weights"]]
        x = np.arange(len(names))
        bottom = np.zeros(len(names))
        for k in range(K):
            w = np.array([phase["weights"][s][k] if k < len(phase["weights"][s]) else 0.0 for s in names])
            label = f"expert {k}" + (f" ({tasks[k]})" if k < len(tasks) else "")
            ax.bar(x, w, 0.6, bottom=bottom, color=colors[k], label=label if p_idx == len(phases) - 1 else None)
            bottom += w
        ax.set_ylim(0, 1.05)
        ax.set_xticks(x, names, fontsize=7, rotation=20, ha="right")
        t = phase["after_task"]
        ax.set_title(f"after task {t}" + (f": {tasks[t]}" if t < len(tasks) else ""), fontsize=8)
        if p_idx == 0:
            ax.set_ylabel("mean gate weight")
        ent = ax.twinx()
        ent.plot(x, [phase["entropy"][s] for s in names], "kD", ms=5, label="gate entropy")
        ent.set_ylim(0, max(np.log(max(K, 2)), 1e-3) * 1.05)
        if p_idx == len(phases) - 1:
            ent.set_ylabel("gate entropy (nats)", fontsize=8)
            h1, l1 = ax.get_legend_handles_labels()
            h2, l2 = ent.get_legend_handles_labels()
            fig.legend(h1 + h2, l1 + l2, fontsize=7, loc="outside right upper")
        else:
            ent.set_yticklabels([])
    fig.suptitle(f"Fig. 6: MoPE mean gate weight of each expert per phase (n={len(runs)})\n{title}", fontsize=9)
    return fig


def iteration_stats(runs: Sequence[Run], confidence: float = 0.95) -> dict[str, dict[int, Stat]]:
    """Fig. 4's data: per method and iteration, the success (%) over seeds."""
    values: dict[str, dict[int, list[float]]] = {}
    for run in runs:
        for it in run.data.get("iterations") or []:
            if isinstance(it, dict) and isinstance(it.get("success"), (int, float)) and "iteration" in it:
                values.setdefault(run.method, {}).setdefault(int(it["iteration"]), []).append(100 * float(it["success"]))
    return {m: {k: Stat.of(v, confidence) for k, v in sorted(its.items())}
            for m, its in sorted(values.items(), key=lambda kv: method_rank(kv[0]))}


def plot_iterations(runs: Sequence[Run], title: str, confidence: float = 0.95):
    """Fig. 4(b): success per case-generalization iteration, one line per method, interval bars."""
    stats = iteration_stats(runs, confidence)
    fig = _figure(5.0, 3.4)
    ax = fig.add_subplot()
    for (method, its), color in zip(stats.items(), _colors(len(stats))):
        ks = list(its)
        ax.errorbar(ks, [its[k].mean for k in ks], yerr=_err([its[k] for k in ks]), marker="o", capsize=3,
                    color=color, label=method)
    label_axes(ax, "iteration", "success (%)", (-2, 102))
    ax.set_xticks(sorted({k for its in stats.values() for k in its}))  # iterations are whole numbers
    fig.legend(fontsize=7, loc="outside right upper")
    ax.set_title(f"Fig. 4: success per case-generalization iteration\n{title}", fontsize=9)
    return fig


# ---------------------------------------------------------------------------------- writing
def write_text(path: Path, text: str) -> Path:
    """Writes ``text`` to ``path`` through a temporary sibling and a rename."""
    atomic_write(path, lambda tmp: tmp.write_text(text))
    return path


def write_figure(path: Path, fig) -> Path:
    """Saves ``fig`` as PNG to ``path`` through a temporary sibling and a rename."""
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=120))
    return path


@dataclass
class Report:
    """What :func:`make_report` wrote and found."""

    out: Path
    files: list[Path]
    tables: dict[tuple[str, str, str], list[Row]]
    collection: Collection
    notes: list[str]
    #: Table 1 of every setting, as Markdown.
    table: str


def unfinished_runs(found: Collection) -> list[tuple[Path, str]]:
    """Every unfinished run: its path, and how far it got."""
    runs = [(r.path, f"{r.method}, seed {r.seed}: {r.unfinished_reason}") for r in found.unfinished]
    return runs + [(p, f"started, 0 tasks done (no {RESULTS} yet)") for p in found.started]


def make_report(folder: str | Path, out: str | Path | None = None, confidence: float = 0.95) -> Report:
    """Builds Table 1 and the figures of every run under ``folder`` into ``out``.

    Args:
        folder: searched recursively for ``results.json``.
        out: output folder (default ``<folder>/report``); only this folder is written.
        confidence: level of the Student-t intervals over seeds.

    Returns:
        The written files, the table rows per setting, the runs found and the notes (skipped figures).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder} is not a folder; pass a sweep or experiment folder, e.g. "
                                "runs/continual/scenario_adaptation")
    out = Path(out) if out is not None else folder / "report"
    found = find_runs(folder, exclude=[out])
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    notes: list[str] = []
    tables: dict[tuple[str, str, str], list[Row]] = {}
    md = [f"# mope report: `{folder}`", "",
          f"{len(found.finished)} finished runs, {len(found.unfinished) + len(found.started)} unfinished, "
          f"{len(found.skipped)} skipped.", ""]
    table_md, csv_records, gate_csv = [], [], []

    for setting, by_method in group_by_setting(found.finished).items():
        scenarios = scenarios_of(by_method)
        tasks = next(iter(by_method.values()))[0].tasks
        title = setting_title(setting, tasks)
        name = slug(*setting)
        rows = table_rows(by_method, scenarios, confidence)
        tables[setting] = rows
        table = table_markdown(rows, scenarios, confidence,
                               paper_setting=setting[1] == "metadrive" and tuple(tasks) == PAPER_SCENARIOS)
        table_md.append(f"## {title}\n\n{table}")
        csv_records += table_csv_rows(setting, rows, scenarios, confidence)
        md += [f"## {title}", "", table]

        figs = [(f"fig3_{name}.png", "Fig. 3: final success", lambda: plot_final_success(rows, scenarios, title)),
                (f"success_matrices_{name}.png", "Success matrices",
                 lambda: plot_success_matrices(by_method, scenarios, title))]
        if "mope" in by_method and "pen" in by_method:
            figs.append((f"fig5_{name}.png", "Fig. 5: MoPE vs PEN", lambda: plot_mope_vs_pen(by_method, scenarios, title)))
        else:
            notes.append(f"Fig. 5 skipped for {title}: it needs finished mope and pen runs "
                         f"(found: {', '.join(by_method)})")
        mope_runs = [r for r in by_method.get("mope", []) if r.data.get("gates")]
        records = [rec for m, runs in by_method.items() for rec in gate_records(m, runs, scenarios, tasks)]
        gate_csv += [{"experiment": setting[0], "backend": setting[1], "order": setting[2], **rec} for rec in records]
        if records:
            md += ["### Routing after the last task", "",
                   "Mean over seeds. `routing acc.`: share of the scenario's evaluation steps whose largest gate "
                   "weight is on an expert trained on that scenario's task or later; `own expert`: on the expert "
                   "added for that very task. Every phase is in `gates.csv`.", "", routing_markdown(records, tasks)]
        if "mope" in by_method or "pen" in by_method:
            md += ["### No forgetting by design: R[j, j] against R[T−1, j]", "",
                   forgetting_markdown(by_method, tasks, scenarios, confidence=confidence)]
        if mope_runs:
            figs.append((f"fig6_{name}.png", "Fig. 6: MoPE gate weights", lambda: plot_gates(mope_runs, scenarios, title)))
        else:
            notes.append(f"Fig. 6 skipped for {title}: no finished mope run with gate weights")
        for fname, caption, make in figs:
            files.append(write_figure(out / fname, make()))
            md += [f"### {caption}", "", f"![{caption}]({fname})", ""]

    ceiling = [r for r in found.finished if r.setting[0] == "imitation_ceiling"]
    if ceiling:
        text = ceiling_markdown(ceiling, confidence)
        files.append(write_text(out / "imitation_ceiling.md", f"# The imitation ceiling (`{folder}`)\n\n{text}"))
        md += ["## The imitation ceiling", "", text]

    by_exp: dict[tuple[str, str], list[Run]] = {}
    for run in found.iterations:
        by_exp.setdefault(run.setting[:2], []).append(run)
    for (experiment, backend), runs in sorted(by_exp.items()):
        if not iteration_stats(runs, confidence):
            notes.append(f"Fig. 4 skipped for {experiment} · {backend}: its `iterations` entries have no "
                         "`iteration` / `success` values")
            continue
        fname = f"fig4_{slug(experiment, backend)}.png"
        files.append(write_figure(out / fname, plot_iterations(runs, f"{experiment} · {backend}", confidence)))
        md += [f"## Fig. 4: case generalization ({experiment} · {backend})", "", f"![Fig. 4]({fname})", ""]
    if not by_exp:
        notes.append("Fig. 4 skipped: no run has an `iterations` list (case-generalization runs)")
    notes.append("Fig. 7 (failure renders) is not produced by the report")

    if not found.finished:
        notes.insert(0, "No finished run: Table 1 and Figs. 3, 5, 6 are empty")
    table_text = "\n".join(table_md) if table_md else "No finished run.\n"
    files.append(write_text(out / "table1.md", f"# Table 1 (`{folder}`)\n\n{table_text}"))
    files.append(write_text(out / "table1.csv", _csv_text(csv_records)))
    if gate_csv:
        files.append(write_text(out / "gates.csv", _csv_text(gate_csv)))

    md += ["## Unfinished runs", ""]
    md += [f"- `{p}`: {how}" for p, how in unfinished_runs(found)] or ["None."]
    md += ["", "## Skipped results files", ""]
    md += [f"- `{p}`: {why}" for p, why in found.skipped] or ["None."]
    md += ["", "## Notes", ""] + [f"- {n}" for n in notes] + [""]
    markdown = "\n".join(md)
    files.append(write_text(out / "report.md", markdown))
    return Report(out, files, tables, found, notes, table_text)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mope.report", description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", type=Path, help="folder searched recursively for results.json")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: <folder>/report)")
    parser.add_argument("--confidence", type=float, default=0.95, help="level of the intervals over seeds")
    args = parser.parse_args(argv)
    try:
        rep = make_report(args.folder, args.out, args.confidence)
    except FileNotFoundError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(rep.table)
    c = rep.collection
    unfinished = unfinished_runs(c)
    if unfinished:
        print(f"unfinished runs ({len(unfinished)}):")
        for p, how in unfinished:
            print(f"  {p}: {how}")
    for p, why in c.skipped:
        print(f"skipped {p}: {why}")
    for n in rep.notes:
        print(f"note: {n}")
    print("written:")
    for f in rep.files:
        print(f"  {f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
