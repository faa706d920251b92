"""The report's orchestration: every run under a folder into Table 1, the figures and ``report.md``.

:func:`make_report` finds the runs (:mod:`mope.report.runs`), groups them by setting, computes the
statistics, tables and gate records, draws the figures, and writes each file into the output folder
through a temporary sibling and a rename. It is the only module of the package that writes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from mope.io import atomic_write_text
from mope.plotting import write_png
from mope.report.ceiling import ceiling_markdown
from mope.report.cost import cost_csv_rows, cost_markdown, cost_records, iteration_cost_markdown
from mope.report.figures import (DPI, fig7_cases, plot_fig7, plot_final_success, plot_gates, plot_iterations,
                                 plot_mope_vs_pen, plot_success_matrices)
from mope.report.gates import bandit_head_records, bandit_markdown, gate_records, routing_markdown
from mope.report.reproduce import Reproduction, compare, reproductions_csv_rows, reproductions_markdown
from mope.report.runs import Collection, Run, as_folders, find_runs, group_by_setting, method_rank, scenarios_of
from mope.report.stats import Row, iteration_stats, table_rows
from mope.report.tables import (PAPER_FIG4, PAPER_SCENARIOS, csv_text, episode_pairs, episode_pairs_markdown,
                                forgetting_markdown, is_mope_label, iterations_markdown, label_error_markdown,
                                paired_csv_rows, paired_markdown, setting_title, slug, table_csv_rows, table_markdown,
                                variants_markdown)
from mope.results import RESULTS_FILE


#: The folder of a report's output that holds a copy of each run's ``results.json``.
RECORDS_DIR = "records"
#: The per-episode files of a run folder that go into its record's folder beside ``results.json``: a continual
#: run's per task, a case-generalization run's per iteration.
EPISODES_GLOBS = ("episodes_task_*.json", "episodes_iter_*.json")
#: What the report says above its seeds × episodes table.
EPISODE_PAIRS_TEXT = (
    "Both methods of a seed play the same held-out episodes, so their outcomes pair episode by episode. Seeds "
    "count where both runs kept their final episodes (`episodes_task_<T-1>.json`, or a case-generalization "
    "run's last `episodes_iter_<k>.json`; records transcribed from a results page did not). The interval is a "
    "two-level percentile bootstrap: seeds with replacement, then each drawn seed's episodes with replacement, "
    "in pairs. With a handful of seeds it only sees the seed-to-seed spread that those seeds show, so it is "
    "narrower than the Student-t interval above, which decides `resolved`. `episode noise`: the standard error "
    "of one seed's difference from its finite episodes; `seed-to-seed SD beyond it`: what more episodes per seed "
    "cannot remove; `seeds needed`: the fewest seeds for which a Student-t interval with this mean and spread would exclude 0 (a planning figure, not a result).")


def record_path(run: Run) -> Path:
    """Where ``run``'s record goes inside a report's :data:`RECORDS_DIR`: by setting, method and seed."""
    experiment, backend, order = run.setting
    return Path(slug(experiment), slug(backend), slug(order), slug(run.method), f"seed={slug(str(run.seed))}",
                RESULTS_FILE)


def write_records(found: Collection, folder: Path) -> list[Path]:
    """Copies the record of every finished and every case-generalization run into ``folder``, with
    the run's per-episode files (``episodes_task_<t>.json``, which the same-episode forgetting table
    and OWL's head table read; ``episodes_iter_<k>.json``, which the variants table reads); each through a
    temporary file and a rename. A record read from that very place is left as it is."""
    written = []
    for run in found.recorded:
        dest = folder / record_path(run)
        src = Path(run.path)
        if dest.resolve() == src.resolve():
            continue
        dest.parent.mkdir(parents=True, exist_ok=True)
        for episodes in sorted(p for pattern in EPISODES_GLOBS for p in src.parent.glob(pattern)):
            written.append(atomic_write_text(dest.parent / episodes.name, episodes.read_text()))
        written.append(atomic_write_text(dest, src.read_text()))
    return written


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
    #: Every run found twice, set beside the one counted (:mod:`mope.report.reproduce`).
    reproductions: list[Reproduction] = field(default_factory=list)


def unfinished_runs(found: Collection) -> list[tuple[Path, str]]:
    """Every unfinished run: its path, and how far it got."""
    runs = [(r.path, f"{r.method}, seed {r.seed}: {r.unfinished_reason}") for r in found.unfinished]
    return runs + [(p, f"started, 0 tasks done (no {RESULTS_FILE} yet)") for p in found.started]


def make_report(folder: str | Path | Sequence[str | Path], out: str | Path | None = None,
                confidence: float = 0.95) -> Report:
    """Builds Table 1 and the figures of every run under ``folder`` into ``out``.

    Args:
        folder: searched recursively for ``results.json``; or several folders, read in the order
            given (a run found twice counts once, from the first folder: see
            :func:`~mope.report.runs.find_runs`). A committed report's ``records/`` folder is one.
        out: output folder (default ``<first folder>/report``); only this folder is written.
        confidence: level of the Student-t intervals over seeds.

    Returns:
        The written files, the table rows per setting, the runs found and the notes (skipped figures).

    Besides the tables and figures, ``out/records/`` receives a copy of every run's ``results.json``
    (:data:`RECORDS_DIR`), so a committed report keeps the per-seed records its table was computed
    from after the run folders are gone, and a later report can add new seeds to them.
    """
    folders = as_folders(folder)
    if not folders:
        raise FileNotFoundError("no folder given; pass a sweep or experiment folder, e.g. "
                                "runs/continual/scenario_adaptation")
    for f in folders:
        if not f.is_dir():
            raise FileNotFoundError(f"{f} is not a folder; pass a sweep or experiment folder, e.g. "
                                    "runs/continual/scenario_adaptation")
    out = Path(out) if out is not None else folders[0] / "report"
    # The output folder is left out of the search, except where a folder given is inside it (a
    # report regenerated from its own records/).
    inside_out = any(f.resolve().is_relative_to(out.resolve()) for f in folders)
    found = find_runs(folders, exclude=[] if inside_out else [out])
    folder = ", ".join(str(f) for f in folders)
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    notes: list[str] = []
    tables: dict[tuple[str, str, str], list[Row]] = {}
    md = [f"# mope report: `{folder}`", "",
          f"{len(found.finished)} finished runs, {len(found.unfinished) + len(found.started)} unfinished, "
          f"{len(found.skipped)} skipped.", ""]
    table_md, csv_records, gate_csv, cost_csv, bandit_csv, paired_csv = [], [], [], [], [], []

    for setting, by_method in group_by_setting(found.finished).items():
        scenarios = scenarios_of(by_method)
        tasks = next(iter(by_method.values()))[0].tasks
        title = setting_title(setting, tasks)
        name = slug(*setting)
        rows = table_rows(by_method, scenarios, confidence)
        tables[setting] = rows
        table = table_markdown(rows, scenarios, confidence,
                               paper_setting=setting[1] == "metadrive" and tuple(tasks) == PAPER_SCENARIOS)
        paired = paired_markdown(by_method, scenarios, confidence)
        if paired:
            paired = (f"Paired differences (MoPE row − other method, points of final success; "
                      f"{confidence:.0%} Student-t interval over the seeds both finished; `seeds needed`: the fewest seeds "
                      f"for which an interval of this mean and seed-to-seed spread would exclude 0, a planning "
                      f"figure):\n\n{paired}")
        table_md.append(f"## {title}\n\n{table}" + (f"\n{paired}" if paired else ""))
        csv_records += table_csv_rows(setting, rows, scenarios, confidence)
        md += [f"## {title}", "", table] + (["### MoPE against each method, paired by seed", "", paired] if paired else [])
        pairs = episode_pairs(by_method, scenarios, confidence)
        if pairs:
            md += ["### MoPE against each method on the same episodes: seeds × episodes", "", EPISODE_PAIRS_TEXT, "",
                   episode_pairs_markdown(pairs, confidence)]
        paired_csv += paired_csv_rows(setting, by_method, scenarios, pairs, confidence)

        figs = [(f"fig3_{name}.png", "Fig. 3: final success", lambda: plot_final_success(rows, scenarios, title)),
                (f"success_matrices_{name}.png", "Success matrices",
                 lambda: plot_success_matrices(by_method, scenarios, title))]
        mope_labels = [m for m in by_method if is_mope_label(m)]  # mope first, then its variants
        mope_labels.sort(key=lambda m: m != "mope")
        if mope_labels and "pen" in by_method:
            figs.append((f"fig5_{name}.png", "Fig. 5: MoPE vs PEN",
                         lambda: plot_mope_vs_pen(by_method, scenarios, title, methods=(*mope_labels, "pen"))))
        else:
            notes.append(f"Fig. 5 skipped for {title}: it needs finished mope and pen runs "
                         f"(found: {', '.join(by_method)})")
        gated = {m: [r for r in by_method[m] if r.data.get("gates")] for m in mope_labels}
        records = [rec for m, runs in by_method.items() for rec in gate_records(m, runs, scenarios, tasks)]
        gate_csv += [{"experiment": setting[0], "backend": setting[1], "order": setting[2], **rec} for rec in records]
        if records:
            md += ["### Routing after the last task", "",
                   "Mean over seeds. `routing acc.`: share of the scenario's evaluation steps whose largest gate "
                   "weight is on an expert trained on that scenario's task or later; `own expert`: on the expert "
                   "added for that very task. Every phase is in `gates.csv`.", "", routing_markdown(records, tasks)]
        bandit = [rec for m, runs in by_method.items() for rec in bandit_head_records(m, runs, tasks)]
        bandit_csv += [{"experiment": setting[0], "backend": setting[1], "order": setting[2], **rec} for rec in bandit]
        if bandit:
            md += ["### OWL: which head drove the final episodes", "",
                   "Mean over seeds; the bandit starts afresh on each scenario's stream of episodes, so the "
                   "first episodes show its start-up cost and the last ones where it settled (the oracle row "
                   "always drives with the scenario's own head).", "", bandit_markdown(bandit)]
        costs = cost_records(setting, by_method, confidence)
        cost_csv += cost_csv_rows(costs)
        if any(r["jobs"] for r in costs):
            md += ["### What a job costs", "", cost_markdown(costs, confidence=confidence)]
        grown = [m for m in by_method if is_mope_label(m) or m == "pen"]
        if grown:
            md += ["### No forgetting by design: R[j, j] against R[T−1, j]", "",
                   forgetting_markdown(by_method, tasks, scenarios, methods=grown, confidence=confidence)]
        for m, runs in gated.items():
            if runs:  # fig6_<setting>.png for mope, fig6_<setting>_<label>.png for each variant
                fname = f"fig6_{name}.png" if m == "mope" else f"fig6_{slug(name, m)}.png"
                figs.append((fname, f"Fig. 6: {m} gate weights",
                             lambda runs=runs, m=m: plot_gates(runs, scenarios, f"{title} ({m})")))
        if not any(gated.values()):
            notes.append(f"Fig. 6 skipped for {title}: no finished mope run with gate weights")
        for fname, caption, make in figs:
            files.append(write_png(out / fname, make(), dpi=DPI))
            md += [f"### {caption}", "", f"![{caption}]({fname})", ""]

    ceiling = [r for r in found.finished if str(r.data.get("experiment")) == "imitation_ceiling"]  # every protocol
    if ceiling:
        text = ceiling_markdown(ceiling, confidence)
        files.append(atomic_write_text(out / "imitation_ceiling.md", f"# The imitation ceiling (`{folder}`)\n\n{text}"))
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
        paper = PAPER_FIG4 if backend == "metadrive" else None  # the paper's Fig. 4 is MetaDrive's
        files.append(write_png(out / fname, plot_iterations(runs, f"{experiment} · {backend}", confidence, paper),
                               dpi=DPI))
        md += [f"## Fig. 4: case generalization ({experiment} · {backend})", "", f"![Fig. 4]({fname})", "",
               "Urban success (%) per iteration (iteration 0: the stream alone):", "",
               iterations_markdown(runs, confidence, paper)]
        errors = label_error_markdown(runs)
        if errors:
            md += ["### Forgetting across iterations", "", errors]
        variants = variants_markdown(runs)
        if variants:
            md += ["### Variants against their base run, episode by episode", "", variants]
        iteration_cost = iteration_cost_markdown(runs, confidence=confidence)
        if iteration_cost:
            md += ["### What an iteration costs", "", iteration_cost]
    if not by_exp:
        notes.append("Fig. 4 skipped: no run has an `iterations` list (case-generalization runs)")
    rendered = 0
    for (experiment, backend), runs in sorted(by_exp.items()):
        for run in sorted(runs, key=lambda r: (method_rank(r.method), str(r.seed))):
            if not fig7_cases(run):
                continue
            if not rendered:
                md += ["## Fig. 7: failure cases before and after", "",
                       "Each run's iteration-0 failure cases (`case_generalization.renders` of them), top-down at the "
                       "step where π_0's episode ended: π_0 on the left, the last iteration's policy on the right "
                       "(the same held-out seed, played again).", ""]
            fname = f"fig7_{slug(experiment, backend, run.method, f'seed={run.seed}')}.png"
            files.append(write_png(out / fname, plot_fig7(run, f"{experiment} · {backend} · {run.method}, seed "
                                                               f"{run.seed}"), dpi=DPI))
            md += [f"### {run.method}, seed {run.seed} ({experiment} · {backend})", "", f"![Fig. 7]({fname})", ""]
            rendered += 1
    if by_exp and not rendered:
        notes.append("Fig. 7 skipped: no case-generalization run folder holds its renders (fig7/, written when "
                     "case_generalization.renders > 0; archived records carry none)")

    if not found.finished:
        notes.insert(0, "No finished run: Table 1 and Figs. 3, 5, 6 are empty")
    table_text = "\n".join(table_md) if table_md else "No finished run.\n"
    files.append(atomic_write_text(out / "table1.md", f"# Table 1 (`{folder}`)\n\n{table_text}"))
    files.append(atomic_write_text(out / "table1.csv", csv_text(csv_records)))
    if gate_csv:
        files.append(atomic_write_text(out / "gates.csv", csv_text(gate_csv)))
    if bandit_csv:
        files.append(atomic_write_text(out / "owl_heads.csv", csv_text(bandit_csv)))
    if cost_csv:
        files.append(atomic_write_text(out / "cost.csv", csv_text(cost_csv)))
    if paired_csv:
        files.append(atomic_write_text(out / "paired.csv", csv_text(paired_csv)))

    records = write_records(found, out / RECORDS_DIR)
    files += records
    read = {Path(r.path).resolve() for r in found.recorded}
    kept = {p.resolve() for p in records} | read
    stale = [p for p in sorted((out / RECORDS_DIR).rglob(RESULTS_FILE)) if p.resolve() not in kept]
    if stale:
        notes.append(f"{len(stale)} record(s) already in {out / RECORDS_DIR} were not read by this report and are "
                     "left as they were (pass that folder as well to count them, or remove them): "
                     + ", ".join(str(p.parent.relative_to(out / RECORDS_DIR)) for p in stale))
    archived = [r for r in found.finished if r.archived]
    if archived:
        by_source: dict[str, list[str]] = {}
        for r in archived:
            by_source.setdefault(str(r.archived.get("source", "?")), []).append(f"{r.method} {r.seed}")
        notes.append(f"{len(archived)} finished run(s) are archived records, not run folders (their `archived` "
                     "key says from where): " + "; ".join(f"{', '.join(runs)}: {src}" for src, runs in by_source.items()))
        partial = [r for r in archived if r.tasks_done < len(r.tasks)]
        if partial:
            notes.append(f"{len(partial)} of them hold only the final row of the success matrix: they count in "
                         "the final-success columns and the paired differences, not in forgetting, BWT or FWT")

    reproductions = [compare(a, b) for a, b in found.repeats]
    if reproductions:
        files.append(atomic_write_text(out / "reproductions.csv", csv_text(reproductions_csv_rows(reproductions))))
    md += reproductions_markdown(reproductions)
    md += ["## Unfinished runs", ""]
    md += [f"- `{p}`: {how}" for p, how in unfinished_runs(found)] or ["None."]
    md += ["", "## Skipped results files", ""]
    md += [f"- `{p}`: {why}" for p, why in found.skipped] or ["None."]
    md += ["", "## Notes", ""] + [f"- {n}" for n in notes] + [""]
    markdown = "\n".join(md)
    files.append(atomic_write_text(out / "report.md", markdown))
    return Report(out, files, tables, found, notes, table_text, reproductions)
