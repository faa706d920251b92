"""The report's figures: final success, success matrices, MoPE against PEN, gate weights, iterations.

They are the paper's Figs. 3, 5, 6 and 4(b), and every method's success matrix, as bare matplotlib figures.

Each ``plot_*`` returns a figure and writes nothing; :func:`mope.report.build.make_report` saves it with
:func:`mope.plotting.write_png` at :data:`DPI`. The primitives (figure, colours, axis style) are
:mod:`mope.plotting`'s.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

from mope.envs.layout import OUTCOME_KEYS
from mope.plotting import colors, figure, label_axes
from mope.report.gates import gate_phases
from mope.report.runs import Run
from mope.report.stats import Row, Stat, iteration_stats, labeler_stat, mean_matrix

#: Resolution of the report's PNGs.
DPI = 120


def _err(stats: Sequence[Stat]) -> np.ndarray:
    """Error-bar half-widths of ``stats`` (0 where a single seed leaves the interval undefined)."""
    return np.array([0.0 if not np.isfinite(s.half) else s.half for s in stats])


def plot_final_success(rows: Sequence[Row], scenarios: Sequence[str], title: str):
    """Fig. 3: final success per scenario, one bar per method, interval bars."""
    fig = figure(max(6.0, 1.2 + 0.5 * len(rows) * len(scenarios)), 3.8)
    ax = fig.add_subplot()
    width = 0.8 / max(1, len(rows))
    x = np.arange(len(scenarios))
    for k, (row, color) in enumerate(zip(rows, colors(len(rows)))):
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
    fig = figure(3.2 * cols, 2.8 * nrows + 0.4)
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
    fig = figure(max(3.0 * len(scenarios), 6.0), 3.4)  # one scenario (case generalization) still fits its legend
    tasks = runs_by_method[methods[0]][0].tasks
    for j, s in enumerate(scenarios):
        ax = fig.add_subplot(1, len(scenarios), j + 1)
        for method, color in zip(methods, colors(len(methods))):
            runs = runs_by_method[method]
            stats = []
            for t in range(len(tasks)):
                vals = [100 * r.success()[t, r.eval_scenarios.index(s)] for r in runs if s in r.eval_scenarios]
                stats.append(Stat.of(vals, confidence))
            ax.errorbar(range(len(tasks)), [st.mean for st in stats], yerr=_err(stats), marker="o", capsize=3,
                        color=color, label=f"{method} (n={len(runs)})")
        ax.set_xticks(range(len(tasks)), [f"{t}: {n}" for t, n in enumerate(tasks)], fontsize=7, rotation=20, ha="right")
        ax.set_xlabel("after task", fontsize=8)
        ax.set_ylim(-2, 102)
        ax.set_title(s, fontsize=9)
        ax.grid(alpha=0.3)
        if j == 0:
            ax.set_ylabel("success (%)")
            fig.legend(fontsize=7, loc="outside lower center", ncols=len(methods))
    fig.suptitle(f"Fig. 5: MoPE vs PEN, success after each task\n{title}", fontsize=9)
    return fig



def plot_gates(runs: Sequence[Run], scenarios: Sequence[str], title: str):
    """Fig. 6: per phase, stacked mean gate weights of the experts on each scenario, and the gate entropy."""
    phases = gate_phases(runs, scenarios)
    tasks, experts = runs[0].tasks, runs[0].expert_tasks
    K = max((len(w) for p in phases for w in p["weights"].values()), default=1)
    palette = colors(K)
    fig = figure(2.5 + 3.0 * len(phases), 3.6)
    axes = []
    for p_idx, phase in enumerate(phases):
        ax = fig.add_subplot(1, len(phases), p_idx + 1, sharey=axes[0] if axes else None)
        axes.append(ax)
        names = [s for s in scenarios if s in phase["weights"]]
        x = np.arange(len(names))
        bottom = np.zeros(len(names))
        for k in range(K):
            w = np.array([phase["weights"][s][k] if k < len(phase["weights"][s]) else 0.0 for s in names])
            label = f"expert {k}" + (f" ({experts[k]})" if k < len(experts) else "")
            ax.bar(x, w, 0.6, bottom=bottom, color=palette[k], label=label if p_idx == len(phases) - 1 else None)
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



def plot_iterations(runs: Sequence[Run], title: str, confidence: float = 0.95,
                    paper: dict[str, dict[int, float]] | None = None):
    """Fig. 4(b): success per case-generalization iteration, one line per method (mean over seeds, interval bars,
    ``n`` seeds in the legend); the labeler's own success on the same episodes as a dashed line where the runs
    measured it (``labeler_eval``); ``paper``'s figures ({method: {iteration: %}}) as open stars."""
    stats = iteration_stats(runs, confidence)
    fig = figure(5.4, 3.4)
    ax = fig.add_subplot()
    palette = dict(zip(stats, colors(len(stats))))
    for i, (method, its) in enumerate(stats.items()):
        ks = list(its)
        n = sorted({its[k].n for k in ks})
        dodge = 0.06 * (i - (len(stats) - 1) / 2)  # side by side, so that overlapping bars stay readable
        ax.errorbar([k + dodge for k in ks], [its[k].mean for k in ks], yerr=_err([its[k] for k in ks]), marker="o", capsize=3,
                    color=palette[method], label=f"{method} (n={n[0]}{f'–{n[-1]}' if n[-1] != n[0] else ''})")
    lab = labeler_stat(runs, confidence)
    if lab.n:
        ax.axhline(lab.mean, color="0.35", linestyle="--", linewidth=1.2, label=f"labeler itself ({lab.mean:.0f} %)")
    for method, its in (paper or {}).items():
        ks = sorted(its)
        ax.plot(ks, [its[k] for k in ks], linestyle="none", marker="*", markersize=10, markerfacecolor="none",
                color=palette.get(method, "k"), label=f"paper's {method}")
    label_axes(ax, "iteration", "success (%)", (-2, 102))
    ax.set_xticks(sorted({k for its in stats.values() for k in its}))  # iterations are whole numbers
    fig.legend(fontsize=7, loc="outside right upper")
    ax.set_title(f"Fig. 4: success per case-generalization iteration\n{title}", fontsize=9)
    return fig


def render_outcome(outcome: dict | None, step: int) -> str:
    """How a Fig. 7 frame's episode stood at ``step``: the flags that had ended it there, or "still driving"."""
    ended = [k.replace("_", " ") for k in OUTCOME_KEYS if (outcome or {}).get(k)]
    return f"{' + '.join(ended) if ended else 'still driving'} at step {step}"


def fig7_cases(run: Run) -> list[tuple[dict, Path, Path]]:
    """The Fig. 7 cases of a case-generalization run whose folder holds its renders: ``(case, before.png,
    after.png)`` for each case of its ``renders`` list whose two PNGs are in the run's ``fig7/`` folder."""
    folder = Path(run.path).parent / "fig7"
    cases = []
    for case in run.data.get("renders") or []:
        pair = tuple(folder / f"seed={case.get('seed')}_{when}.png" for when in ("before", "after"))
        if all(p.is_file() for p in pair):
            cases.append((case, *pair))
    return cases


def plot_fig7(run: Run, title: str):
    """Fig. 7: each iteration-0 failure case of one run, top-down, under π_0 (left) and π_N (right) at the step
    where π_0's episode ended."""
    from matplotlib.image import imread

    cases = fig7_cases(run)
    if not cases:
        raise ValueError(f"{run.path}: no Fig. 7 renders next to it (fig7/seed=<s>_before.png / _after.png)")
    last = max((int(it.get("iteration", 0)) for it in run.data.get("iterations") or []), default=0)
    fig = figure(6.0, 3.1 * len(cases))
    axes = fig.subplots(len(cases), 2, squeeze=False)
    for row, (case, before, after) in zip(axes, cases):
        step = int(case.get("failure_step", 0))
        for ax, png, who, when in ((row[0], before, "π_0", "before"), (row[1], after, f"π_{last}", "after")):
            ax.imshow(imread(png))
            ax.set_axis_off()
            ax.set_title(f"seed {case.get('seed')}, {who}: {render_outcome(case.get(when), step)}", fontsize=8)
    fig.suptitle(f"Fig. 7: failure cases before and after case generalization\n{title}", fontsize=9)
    return fig
