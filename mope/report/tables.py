"""The report's tables: Table 1 beside the paper's numbers (Markdown and CSV records), and R[j, j] against R[T−1, j].

Each function turns statistics (:mod:`mope.report.stats`) into text; the files are written by
:func:`mope.report.build.make_report`.
"""

from __future__ import annotations

import csv
import io
import math
import re
from typing import Sequence

import numpy as np
from scipy import stats

from mope.report.runs import Run, method_rank
from mope.report.stats import (CL_COLUMNS, DASH, EpisodePairs, Row, Stat, iteration_stats, labeler_stat,
                               paired_difference, paired_episodes, paired_iterations, seeds_needed)

#: The paper's Table 1 (final success, %, MetaDrive, stream intersection → circular → roundabout).
PAPER_TABLE1: dict[str, dict[str, float]] = {
    "er": {"intersection": 89.56, "circular": 99.01, "roundabout": 79.43},
    "ewc": {"intersection": 95.56, "circular": 93.04, "roundabout": 15.49},
    "owl": {"intersection": 96.84, "circular": 98.7, "roundabout": 55.49},
    "mope": {"intersection": 96.44, "circular": 99.43, "roundabout": 84.17},
}
#: The paper's Fig. 4 (MetaDrive urban success, %, MoPE) as its text gives it (§IV-C: "The second iteration reaches
#: 84%", "the third iteration achieves the highest success rate of 87%"), at our iteration numbers (0: the stream
#: alone). The paper gives no figure for its first iteration or for the other methods.
PAPER_FIG4: dict[str, dict[int, float]] = {"mope": {2: 84.0, 3: 87.0}}
#: The paper's stream: a scenario named here gets a ``paper`` column beside ours.
PAPER_SCENARIOS = ("intersection", "circular", "roundabout")


def setting_title(setting: tuple[str, str, str], tasks: Sequence[str]) -> str:
    """A setting's heading: ``experiment · backend · order (task → task → …)``."""
    experiment, backend, order = setting
    return f"{experiment} · {backend} · {order} ({' → '.join(tasks)})"


def slug(*parts: str) -> str:
    """A file-name-safe join of ``parts``."""
    return "_".join(re.sub(r"[^A-Za-z0-9_.=-]+", "-", p).strip("-") for p in parts)


def paper_value(method: str, scenario: str) -> float | None:
    """The paper's Table 1 number (%) for ``method`` on ``scenario`` (``None`` where it has none)."""
    return PAPER_TABLE1.get(method, {}).get(scenario)


def iterations_markdown(runs: Sequence[Run], confidence: float = 0.95,
                        paper: dict[str, dict[int, float]] | None = None) -> str:
    """Fig. 4's numbers: per method and iteration the urban success (%) as mean ± the half-width of its interval over
    seeds, with the seeds per method (a cell over fewer of them, where a run is still going, says its ``n``); the
    labeler's own success on the same episodes (``labeler_eval``) and ``paper``'s figures as rows below."""
    stats = iteration_stats(runs, confidence)
    ks = sorted({k for its in stats.values() for k in its})
    if not ks:
        return ""
    seeds = {m: sorted({r.seed for r in runs if r.method == m}, key=str) for m in stats}
    lines = ["| method | seeds | " + " | ".join(f"iteration {k}" for k in ks) + " |",
             "|---|---|" + "---:|" * len(ks)]
    for m, its in stats.items():
        of = len(seeds[m])  # a cell over fewer seeds than its row lists says how many
        lines.append(f"| {m} | {', '.join(map(str, seeds[m]))} | "
                     + " | ".join(DASH if k not in its else its[k].text(1) + (f" (n={its[k].n})" if 1 < its[k].n < of
                                                                               else "") for k in ks) + " |")
    lab = labeler_stat(runs, confidence)
    if lab.n:
        cell = f"{lab.mean:.1f}" if lab.n == 1 or lab.half == 0 else lab.text(1)  # one driver, one figure per folder
        lines.append(f"| the labeler itself, same episodes | {lab.n} run{'s' if lab.n > 1 else ''} | "
                     + " | ".join([cell] * len(ks)) + " |")
    for m, its in (paper or {}).items():
        lines.append(f"| the paper's {m} | | " + " | ".join(DASH if its.get(k) is None else f"{its[k]:.0f}" for k in ks) + " |")
    return "\n".join(lines) + (f"\n\n± is the half-width of the {confidence:.0%} t interval over seeds; (n=1): one seed."
                               " Every iteration plays the same held-out episodes.\n")


def label_error_markdown(runs: Sequence[Run]) -> str:
    """Forgetting across iterations: per method, π_k's error on each aggregated dataset W_j (the iteration rows'
    ``label_error``: mean ‖action − label‖² over W_j's rows), averaged over the seeds that recorded it. The diagonal is
    the fit of the data just learnt, the cells left of it what is left of the earlier iterations' data."""
    cells: dict[str, dict[tuple[int, int], list[float]]] = {}
    for run in runs:
        for it in run.data.get("iterations") or []:
            for key, v in ((it.get("label_error") or {}) if isinstance(it, dict) else {}).items():
                if isinstance(v, (int, float)) and str(key).startswith("W_"):
                    cells.setdefault(run.method, {}).setdefault((int(it["iteration"]), int(key[2:])), []).append(float(v))
    if not cells:
        return ""
    lines = []
    for m in sorted(cells, key=method_rank):
        ks = sorted({k for k, _ in cells[m]})
        js = sorted({j for _, j in cells[m]})
        lines += [f"**{m}**", "", "| policy | " + " | ".join(f"on W_{j}" for j in js) + " | seeds |",
                  "|---|" + "---:|" * len(js) + "---:|"]
        for k in ks:
            vals = [cells[m].get((k, j)) for j in js]
            n = max(len(v) for v in vals if v)
            lines.append(f"| π_{k} | " + " | ".join(DASH if not v else f"{np.mean(v):.3f}" for v in vals) + f" | {n} |")
        lines.append("")
    return ("π_k's error on each aggregated dataset W_j: the mean over W_j's rows of ‖π_k's action − the label‖², "
            "averaged over seeds. The diagonal is the fit of the data just learnt; left of it, what is left of the "
            "earlier iterations' data.\n\n" + "\n".join(lines))


def variants_markdown(runs: Sequence[Run]) -> str:
    """Every labelled variant of a case-generalization run (a run whose ``label`` is not its ``method``, e.g.
    ``label=er_all`` with ``method=er``) against the unlabelled run of its method and seed, iteration by iteration
    and episode by episode: both play the same held-out seeds, so each episode's outcome pairs."""
    base = {(r.method, str(r.seed)): r for r in runs if not r.is_variant}
    lines = []
    for v in sorted((r for r in runs if r.is_variant), key=lambda r: (r.method, str(r.seed))):
        b = base.get((v.base_method, str(v.seed)))
        for row in paired_iterations(b, v) if b is not None else []:
            lines.append(f"| {v.method} | {v.base_method} | {v.seed} | {row.iteration} | {100 * row.variant:.0f} | "
                         f"{100 * row.base:.0f} | {row.episodes} | {row.won} | {row.lost} | {row.p:.2g} |")
    if not lines:
        return ""
    return ("| variant | against | seed | iteration | variant (%) | against (%) | episodes | won | lost | "
            "sign-test p |\n|---|---|---|---:|---:|---:|---:|---:|---:|---:|\n" + "\n".join(lines) + "\n\n"
            "`won`: episodes the variant arrived in and its base run did not; `lost`: the reverse; ties are left out of "
            "the two-sided exact sign test. The test treats the episodes as independent trials: under "
            "`protocol=paper` they share one map, so a deterministic policy can play one trajectory in many of them, "
            "and p is then too small. Read it within one seed; seeds are not pooled here.\n")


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
        cells += [_cell_of_row(row.cl[k], len(row.seeds)) for k, _ in CL_COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    note = (f"Final success (%) after the last task on each evaluation scenario: mean ± half-width of the "
            f"{confidence:.0%} Student-t interval over seeds ((n=1): one seed, no interval). `paper`: Table 1 of "
            "the paper (MetaDrive, stream intersection → circular → roundabout). `average`: final success averaged "
            "over the task scenarios; forgetting, BWT and FWT in percentage points (FWT: GEM's, against the "
            "untrained policy). A cell over fewer seeds than its row (a record with only a final row has no "
            "forgetting, BWT or FWT) says how many: `[n of N seeds]`.")
    if not paper_setting:
        note += " This setting (backend or task order) is not the paper's: its numbers are a reference only."
    return "\n".join(lines) + "\n\n" + note + "\n"


def _cell_of_row(stat: Stat, n_row: int, digits: int = 2) -> str:
    """``stat``'s cell in a row of ``n_row`` seeds, saying how many seeds it covers when fewer."""
    if 0 < stat.n < n_row:
        text = f"{stat.mean:.{digits}f}" if stat.n == 1 else stat.text(digits)
        return f"{text} [{stat.n} of {n_row} seeds]"
    return stat.text(digits)


def _num(x: float | None) -> str:
    """A CSV number: four decimals, empty where undefined."""
    return "" if x is None or not np.isfinite(x) else f"{x:.4f}"


def table_csv_rows(setting: tuple[str, str, str], rows: Sequence[Row], scenarios: Sequence[str],
                   confidence: float = 0.95) -> list[dict]:
    """Table 1 as flat records (values in %, interval bounds at ``confidence``; empty where undefined)."""
    num = _num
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
            rec.update({f"{name}_mean": num(st.mean), f"{name}_ci_low": num(st.low), f"{name}_ci_high": num(st.high),
                        f"{name}_n_seeds": st.n})
        out.append(rec)
    return out


def csv_text(records: Sequence[dict]) -> str:
    """``records`` as CSV: the columns in order of first appearance, empty where a record lacks one."""
    fields: list[str] = []
    for rec in records:
        fields += [k for k in rec if k not in fields]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, restval="")
    w.writeheader()
    w.writerows(records)
    return buf.getvalue()


def forgetting_markdown(runs_by_method: dict[str, list[Run]], tasks: Sequence[str], scenarios: Sequence[str],
                        methods: Sequence[str] = ("mope", "pen"), confidence: float = 0.95) -> str:
    """R[j, j] (right after task j) against R[T−1, j] (after the last task), in %, mean ± interval.

    The last row may have more episodes than R[j, j] (``continual.eval.final_episodes``): the
    ``same episodes`` columns compare the two on the episode seeds both evaluated (from the run
    folders' ``episodes_task_<t>.json``), and count the episodes whose outcome changed.
    """
    lines = ["| method | scenario | R[j, j] | R[T−1, j] | R[T−1, j] − R[j, j] | same episodes: R[T−1, j] − R[j, j] "
             "| outcomes changed |", "|---|---|---|---|---|---|---|"]
    for m in methods:
        for j, s in enumerate(tasks):
            if m not in runs_by_method or s not in scenarios:
                continue
            pairs, same, changed, compared = [], [], 0, 0
            for r in runs_by_method[m]:
                R = r.success()
                col = r.eval_scenarios.index(s)
                pairs.append((100 * R[j, col], 100 * R[-1, col]))
                before, after = r.episodes(j), r.episodes(len(r.tasks) - 1)
                if before and after and s in before and s in after:
                    seeds = sorted(set(before[s]) & set(after[s]))
                    if seeds:
                        same.append(100 * (sum(after[s][k] for k in seeds) - sum(before[s][k] for k in seeds)) / len(seeds))
                        changed += sum(after[s][k] != before[s][k] for k in seeds)
                        compared += len(seeds)
            a, b = Stat.of([p[0] for p in pairs], confidence), Stat.of([p[1] for p in pairs], confidence)
            d = Stat.of([p[1] - p[0] for p in pairs], confidence)
            same_text = Stat.of(same, confidence).text(1) if same else DASH
            changed_text = f"{changed} of {compared}" if compared else DASH
            lines.append(f"| {m} | {s} | {a.text(1)} | {b.text(1)} | {d.text(1)} | {same_text} | {changed_text} |")
    return "\n".join(lines) + "\n"


def is_mope_label(method: str) -> bool:
    """A MoPE row: ``mope`` or a variant label of it (``mope_task_top1``…)."""
    return method == "mope" or method.startswith("mope_")


def _mope_pairs(runs_by_method: dict[str, list[Run]]):
    """(MoPE row, other method) for every MoPE row and every other method, in table order."""
    for ref in [m for m in runs_by_method if is_mope_label(m)]:
        for other in runs_by_method:
            if other != ref:
                yield ref, other


def _seeds_needed_of(stat: Stat, confidence: float) -> int | None:
    """:func:`seeds_needed` for a paired difference's Student-t Stat (its seed-to-seed SD is
    ``half · √n / t``)."""
    if stat.n < 2:
        return None
    sd = stat.half * math.sqrt(stat.n) / float(stats.t.ppf(0.5 + confidence / 2, df=stat.n - 1))
    return seeds_needed(stat.mean, sd, confidence)


def paired_markdown(runs_by_method: dict[str, list[Run]], scenarios: Sequence[str], confidence: float = 0.95) -> str:
    """Every MoPE row against every other method: the paired difference over seeds (points of final
    success) with its interval, and whether the interval excludes 0. Empty without a MoPE row."""
    if not any(is_mope_label(m) for m in runs_by_method):
        return ""
    lines = [f"| MoPE row | vs | paired seeds | Δ average | " + " | ".join(f"Δ {s}" for s in scenarios)
             + " | resolved | seeds needed at this Δ |", "|---|---|---:|---:|" + "---:|" * len(scenarios) + "---|---:|"]
    for ref, other in _mope_pairs(runs_by_method):
        seeds, d = paired_difference(runs_by_method[ref], runs_by_method[other], scenarios, confidence)
        if not seeds:
            continue
        avg = d["average"]
        if avg.n < 2:
            verdict = "one seed"
        elif avg.low > 0:
            verdict = f"{ref} better"
        elif avg.high < 0:
            verdict = f"{other} better"
        else:
            verdict = "no (interval holds 0)"
        cells = " | ".join(d[s].text(1) for s in scenarios)
        need = _seeds_needed_of(avg, confidence)
        lines.append(f"| {ref} | {other} | {len(seeds)} | {avg.text(1)} | {cells} | {verdict} | "
                     f"{DASH if need is None else need} |")
    return "\n".join(lines) + "\n"


def episode_pairs(runs_by_method: dict[str, list[Run]], scenarios: Sequence[str], confidence: float = 0.95,
                  n_resamples: int = 10_000) -> dict[tuple[str, str], EpisodePairs]:
    """:func:`paired_episodes` of every (MoPE row, other method) that has seeds with episode records."""
    out = {}
    for ref, other in _mope_pairs(runs_by_method):
        p = paired_episodes(runs_by_method[ref], runs_by_method[other], scenarios, confidence, n_resamples)
        if p is not None:
            out[ref, other] = p
    return out


def episode_pairs_markdown(pairs: dict[tuple[str, str], EpisodePairs], confidence: float = 0.95) -> str:
    """The seeds × episodes table of :func:`episode_pairs`: the two-level bootstrap interval and how
    much of the spread more episodes or more seeds would remove. Empty when there are no pairs."""
    lines = []
    for (ref, other), p in pairs.items():
        excl = "yes" if p.low > 0 or p.high < 0 else "no"
        if len(p.seeds) < 2:
            excl = "one seed"
        sd = DASH if math.isnan(p.seed_sd) else f"{p.seed_sd:.1f}"
        needed = DASH if p.seeds_needed is None else str(p.seeds_needed)
        lines.append(f"| {ref} | {other} | {len(p.seeds)} | {p.episodes} | {p.mean:.1f} | "
                     f"[{p.low:.1f}, {p.high:.1f}] | {excl} | {p.episode_se:.1f} | {sd} | {needed} |")
    if not lines:
        return ""
    head = ["| MoPE row | vs | seeds with episodes | paired episodes a seed | Δ average | "
            f"{confidence:.0%} bootstrap, seeds × episodes | excludes 0 | episode noise (SE, one seed) | "
            "seed-to-seed SD beyond it | seeds needed at this Δ |",
            "|---|---|---:|---:|---:|---:|---|---:|---:|---:|"]
    return "\n".join(head + lines) + "\n"


def paired_csv_rows(setting: tuple[str, str, str], runs_by_method: dict[str, list[Run]], scenarios: Sequence[str],
                    pairs: dict[tuple[str, str], EpisodePairs], confidence: float = 0.95) -> list[dict]:
    """``paired.csv``: per (MoPE row, other method) the seed-paired Student-t difference of each
    column and the episode-paired bootstrap of ``pairs`` (:func:`episode_pairs`; empty fields for a
    pair without episode records)."""
    num = _num
    out = []
    for ref, other in _mope_pairs(runs_by_method):
        seeds, d = paired_difference(runs_by_method[ref], runs_by_method[other], scenarios, confidence)
        if not seeds:
            continue
        rec = {"experiment": setting[0], "backend": setting[1], "task_order": setting[2], "mope_row": ref, "other": other,
               "paired_seeds": len(seeds)}
        for col in [*scenarios, "average"]:
            rec[f"delta_{col}_mean"] = num(d[col].mean)
            rec[f"delta_{col}_ci_low"] = num(d[col].low)
            rec[f"delta_{col}_ci_high"] = num(d[col].high)
        p = pairs.get((ref, other))
        need = _seeds_needed_of(d["average"], confidence)
        rec["seeds_needed"] = "" if need is None else need
        rec.update({"episode_seeds": len(p.seeds) if p else 0, "episodes_per_seed": p.episodes if p else "",
                    "episode_delta_average": num(p.mean) if p else "",
                    "bootstrap_ci_low": num(p.low) if p else "", "bootstrap_ci_high": num(p.high) if p else "",
                    "episode_se": num(p.episode_se) if p else "", "seed_sd": num(p.seed_sd) if p else "",
                    "episode_seeds_needed": p.seeds_needed if p and p.seeds_needed is not None else ""})
        out.append(rec)
    return out
