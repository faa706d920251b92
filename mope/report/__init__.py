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
  routing accuracy and own-expert share (see :func:`~mope.report.gates.gate_records`); ``report.md``
  adds the routing after the last task and R[j, j] against R[T−1, j] for MoPE and PEN;
- ``fig4_<experiment>_<backend>.png``: success per case-generalization iteration, for runs whose
  results hold an ``iterations`` list (``[{"iteration": k, "success": float, ...}]``), with the labeler's
  own success (``labeler_eval``) and, on MetaDrive, the paper's MoPE (:data:`~mope.report.tables.PAPER_FIG4`);
  ``report.md`` lists the same numbers (:func:`~mope.report.tables.iterations_markdown`) and π_k's error on each
  aggregated dataset W_j (:func:`~mope.report.tables.label_error_markdown`, forgetting across iterations);
- ``imitation_ceiling.md``: for ``+experiment=imitation_ceiling`` runs, each shipped expert's
  held-out success beside one-task and joint behaviour cloning
  (:func:`~mope.report.ceiling.ceiling_markdown`);
- ``reproductions.csv``: every run found twice (a rerun beside the record it reran, e.g. a live
  ``runs/`` folder before a committed report's ``records/``), compared cell by cell, episode by
  episode and loss by loss (:mod:`~mope.report.reproduce`); ``report.md`` says which reproduced;
- ``report.md``: all of it in one page, with the runs that are not finished.

Unfinished runs (``complete: false`` or missing matrix rows) are listed, never averaged in. The
report only reads run folders; it writes only into ``--out``, each file through a temporary
sibling and a rename.

The package, from the ground up (each module imports only modules listed before it):

- :mod:`~mope.report.runs`: :func:`find_runs` reads the run folders into :class:`Run` records;
- :mod:`~mope.report.stats`: means and Student-t intervals over seeds (Table 1's rows, Fig. 4's data);
- :mod:`~mope.report.tables`: Table 1 (Markdown, CSV records), R[j, j] against R[T−1, j];
- :mod:`~mope.report.gates`: gate weights, routing accuracy and the routing table;
- :mod:`~mope.report.reproduce`: a run found twice, compared with the one counted;
- :mod:`~mope.report.ceiling`: the imitation-ceiling table;
- :mod:`~mope.report.figures`: the figures (primitives from :mod:`mope.plotting`);
- :mod:`~mope.report.build`: :func:`make_report`, which writes every file;
- :mod:`~mope.report.cli`: :func:`main`, the command line (``__main__`` runs it).
"""

from __future__ import annotations

from mope.report.build import Report, make_report, unfinished_runs
from mope.report.ceiling import SHIPPED_EXPERTS, ceiling_markdown, expert_eval
from mope.report.cli import main
from mope.report.figures import (plot_final_success, plot_gates, plot_iterations, plot_mope_vs_pen,
                                 plot_success_matrices)
from mope.report.gates import gate_phases, gate_records, own_expert_share, routing_accuracy, routing_markdown
from mope.report.reproduce import Reproduction, compare
from mope.report.runs import METHOD_ORDER, Collection, Run, find_runs, group_by_setting, method_rank, scenarios_of
from mope.report.stats import (CL_COLUMNS, DASH, EpisodePairs, Row, Stat, final_success, iteration_stats,
                               labeler_stat, mean_matrix, paired_difference, paired_episodes, run_metrics, table_rows)
from mope.report.tables import (PAPER_FIG4, PAPER_SCENARIOS, PAPER_TABLE1, episode_pairs, episode_pairs_markdown,
                                forgetting_markdown, is_mope_label, iterations_markdown, label_error_markdown,
                                paired_csv_rows, paired_markdown,
                                paper_value, setting_title, slug, table_csv_rows, table_markdown)

__all__ = [
    "CL_COLUMNS", "DASH", "METHOD_ORDER", "PAPER_FIG4", "PAPER_SCENARIOS", "PAPER_TABLE1", "SHIPPED_EXPERTS", "Collection",
    "Report", "Reproduction", "Row", "Run", "compare", "Stat", "ceiling_markdown", "expert_eval", "final_success", "find_runs",
    "EpisodePairs", "episode_pairs", "episode_pairs_markdown", "forgetting_markdown", "gate_phases", "is_mope_label", "paired_csv_rows",
    "paired_difference", "paired_episodes", "paired_markdown", "gate_records", "group_by_setting", "iteration_stats", "iterations_markdown",
    "label_error_markdown", "labeler_stat", "main",
    "make_report", "mean_matrix", "method_rank", "own_expert_share", "paper_value", "plot_final_success",
    "plot_gates", "plot_iterations", "plot_mope_vs_pen", "plot_success_matrices", "routing_accuracy",
    "routing_markdown", "run_metrics", "scenarios_of", "setting_title", "slug", "table_csv_rows", "table_markdown",
    "table_rows", "unfinished_runs",
]
