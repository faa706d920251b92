"""Runs found twice: did a rerun give the record it reran?

A report reads several folders (a live ``runs/`` sweep before a committed report's ``records/``); a run of
the same setting, method and seed found in two of them counts once, from the first
(:func:`mope.report.runs.find_runs`). The second is not thrown away: :func:`compare` sets the two side by
side, so a rerun of a published sweep says whether it reproduced it: the same identity (the config that
decides the result), the same evaluation matrices cell by cell, the same record of each held-out episode
(its outcome, return and length), and the same final BC loss of each task. An unfinished rerun is compared
on the rows it has, so a long sweep can be checked while it runs.

Episodes are compared exactly. A number (a matrix cell such as a mean return, a loss) counts as the same
when it differs by no more than :data:`ROUNDING` relative: a rerun on another machine can sum the same
episode returns in another order and land one unit in the last place away (seen on MetaDrive's mean
returns). Those cells are counted apart (``rounding``), so "bit-identical" is never claimed for them;
anything larger is listed with both values.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mope.report.runs import Run, float_matrix
from mope.results import comparable_identity

#: Verdicts, in the order the report lists them.
REPRODUCED, DIFFERS, OTHER_CONFIG = "reproduced", "differs", "different config"
#: The largest relative difference of two continuous numbers that still counts as the same (float rounding).
ROUNDING = 1e-9


def same(a: float, b: float) -> bool:
    """Whether ``a`` and ``b`` are equal up to :data:`ROUNDING`, relative to the larger of them (absolute below 1)."""
    return abs(a - b) <= ROUNDING * max(1.0, abs(a), abs(b))


@dataclass
class Reproduction:
    """One run found twice: ``counted`` (the one the tables use) beside ``other``."""

    counted: Run
    other: Run
    #: Identity keys whose values differ (``None``: a record without an identity, not comparable).
    identity_diff: list[str] | None
    #: Matrix cells present in both (every metric).
    cells: int = 0
    #: (metric, task index, scenario, counted value, other value) of every cell that differs.
    cell_diff: list[tuple[str, int, str, float, float]] = field(default_factory=list)
    #: Cells and task losses that are not bit-identical but equal up to float rounding (:func:`same`).
    rounding: int = 0
    #: Held-out episodes present in both runs' ``episodes_task_<t>.json`` (all tasks, all scenarios).
    episodes: int = 0
    #: (task index, scenario, episode seed) of every episode whose record (outcome, return, length) differs.
    episode_diff: list[tuple[int, str, int]] = field(default_factory=list)
    #: Tasks whose final BC loss both runs recorded.
    losses: int = 0
    #: (task index, counted loss, other loss) where they differ.
    loss_diff: list[tuple[int, float, float]] = field(default_factory=list)

    @property
    def rows(self) -> int:
        """Rows of the success matrix both runs have (an unfinished rerun: the rows it has done)."""
        return min(self.counted.tasks_done, self.other.tasks_done)

    @property
    def verdict(self) -> str:
        if self.identity_diff:
            return OTHER_CONFIG
        return DIFFERS if self.cell_diff or self.episode_diff or self.loss_diff else REPRODUCED

    def summary(self) -> str:
        """One line: what was compared and what differs."""
        c = self.counted
        head = f"{c.method}, seed {c.seed} ({' · '.join(c.setting)}): {self.verdict}"
        if self.verdict == OTHER_CONFIG:
            return f"{head} (identity keys {', '.join(self.identity_diff)} differ; not a rerun of the same job)"
        what = (f"{self.rows} of {len(c.tasks)} rows, {self.cells} matrix cells, {self.episodes} episodes, "
                f"{self.losses} task losses")
        unchecked = "; identity not checked (a record without one)" if self.identity_diff is None else ""
        if self.verdict == REPRODUCED:
            exact = (f" ({self.rounding} of these cells and losses equal up to float rounding only)"
                     if self.rounding else "")
            return f"{head}: {what} identical{exact}{unchecked}"
        diffs = [f"{m}[{t}, {s}] {a:.10g} vs {b:.10g}" for m, t, s, a, b in self.cell_diff[:4]]
        diffs += [f"{len(self.episode_diff)} of {self.episodes} episodes"] if self.episode_diff else []
        diffs += [f"loss of task {t} {a:.6g} vs {b:.6g}" for t, a, b in self.loss_diff[:2]]
        more = len(self.cell_diff) - 4
        return (f"{head}: of {what}, {len(self.cell_diff)} cells differ: " + "; ".join(diffs)
                + (f"; and {more} more cells" if more > 0 else "") + unchecked)


def _canonical(x: Any) -> str:
    return json.dumps(x, sort_keys=True, default=str)


def identity_diff(a: dict, b: dict) -> list[str] | None:
    """The top-level identity keys whose values differ (``None`` when either record has no identity), compared as
    :func:`mope.results.comparable_identity` gives them."""
    ia, ib = a.get("identity"), b.get("identity")
    if not isinstance(ia, dict) or not isinstance(ib, dict) or not ia or not ib:
        return None
    ia, ib = comparable_identity(ia), comparable_identity(ib)
    return sorted(k for k in set(ia) | set(ib) if _canonical(ia.get(k)) != _canonical(ib.get(k)))


def _losses(run: Run) -> dict[int, float]:
    """Each task's final BC loss, by task index (``task_stats`` lists the tasks in stream order)."""
    out = {}
    for i, s in enumerate(run.data.get("task_stats") or []):
        if isinstance(s, dict) and isinstance(s.get("loss_bc"), (int, float)) and not isinstance(s["loss_bc"], bool):
            out[i] = float(s["loss_bc"])
    return out


def _episodes(run: Run, task: int) -> dict[str, dict[int, dict]]:
    """Per scenario, each held-out episode's whole record (outcome flags, return to 3 decimals, length; OWL's
    head) by its seed, from ``episodes_task_<task>.json`` (empty when the file is not there)."""
    data = run.episode_records(task) or {}
    return {s: {int(e["seed"]): e for e in rows if isinstance(e, dict) and "seed" in e} for s, rows in data.items()}


def compare(counted: Run, other: Run) -> Reproduction:
    """Sets ``other`` beside ``counted``: identity, every matrix cell both have, each episode's record, each task loss.

    Args:
        counted: the run the report's tables use.
        other: the same setting, method and seed found again (a rerun, or the record it reran).

    Returns:
        The comparison (its ``verdict``: ``reproduced``, ``differs`` or ``different config``).
    """
    rep = Reproduction(counted, other, identity_diff(counted.data, other.data))
    if counted.tasks != other.tasks or counted.eval_scenarios != other.eval_scenarios:
        rep.identity_diff = sorted(set(rep.identity_diff or []) | {"tasks"})
        return rep
    T, scen = len(counted.tasks), counted.eval_scenarios
    ma, mb = counted.data.get("matrices") or {}, other.data.get("matrices") or {}
    for metric in [m for m in ma if m in mb]:
        A, B = float_matrix(ma[metric], T, len(scen)), float_matrix(mb[metric], T, len(scen))
        both = ~np.isnan(A) & ~np.isnan(B)
        rep.cells += int(both.sum())
        for t, j in zip(*np.nonzero(both & (A != B))):
            a, b = float(A[t, j]), float(B[t, j])
            if same(a, b):
                rep.rounding += 1
            else:
                rep.cell_diff.append((metric, int(t), scen[j], a, b))
    for t in range(T):
        ea, eb = _episodes(counted, t), _episodes(other, t)
        for s in [s for s in ea if s in eb]:
            for seed in sorted(set(ea[s]) & set(eb[s])):
                rep.episodes += 1
                if ea[s][seed] != eb[s][seed]:
                    rep.episode_diff.append((t, s, seed))
    la, lb = _losses(counted), _losses(other)
    for t in sorted(set(la) & set(lb)):
        rep.losses += 1
        if la[t] == lb[t]:
            continue
        if same(la[t], lb[t]):
            rep.rounding += 1
        else:
            rep.loss_diff.append((t, la[t], lb[t]))
    return rep


def reproductions_markdown(reps: list[Reproduction]) -> list[str]:
    """The report's section on runs found twice (an empty list when there are none)."""
    if not reps:
        return []
    counts = {v: sum(r.verdict == v for r in reps) for v in (REPRODUCED, DIFFERS, OTHER_CONFIG)}
    md = ["## Runs found twice: reproductions", "",
          "A run of the same setting, method and seed was found in two of the folders read. The tables count the "
          "first; here the second is compared with it: identity (the config that decides the result), every "
          "evaluation matrix cell both have, each held-out episode's record (outcome, return, length) and each task's "
          "final BC loss. Episodes must be equal; a cell (a mean return, say) or a loss may differ by float rounding "
          "(relative "
          f"{ROUNDING:g}; column `rounding`). An unfinished rerun is compared on the rows it has done.", "",
          f"{counts[REPRODUCED]} reproduced, {counts[DIFFERS]} differ, {counts[OTHER_CONFIG]} with another config.", "",
          "| method | seed | setting | verdict | rows | cells | episodes | differing cells | differing episodes | "
          "rounding | counted | compared with |",
          "|---|---:|---|---|---:|---:|---:|---:|---:|---:|---|---|"]
    for r in sorted(reps, key=lambda r: ((DIFFERS, OTHER_CONFIG, REPRODUCED).index(r.verdict), r.counted.setting,
                                          r.counted.method, str(r.counted.seed))):
        md.append(f"| {r.counted.method} | {r.counted.seed} | {' · '.join(r.counted.setting)} | {r.verdict} | "
                  f"{r.rows} | {r.cells} | {r.episodes} | {len(r.cell_diff)} | {len(r.episode_diff)} | "
                  f"{r.rounding} | `{r.counted.path}` | `{r.other.path}` |")
    odd = [r for r in reps if r.verdict != REPRODUCED]
    if odd:
        md += [""] + [f"- {r.summary()}" for r in odd]
    return md + [""]


def reproductions_csv_rows(reps: list[Reproduction]) -> list[dict]:
    """One row per run found twice (``reproductions.csv``)."""
    return [{"method": r.counted.method, "seed": r.counted.seed, "experiment": r.counted.setting[0],
             "backend": r.counted.setting[1], "task_order": r.counted.setting[2], "verdict": r.verdict,
             "rows": r.rows, "cells": r.cells, "differing_cells": len(r.cell_diff), "episodes": r.episodes,
             "differing_episodes": len(r.episode_diff), "losses": r.losses, "differing_losses": len(r.loss_diff),
             "rounding": r.rounding,
             "identity_keys_differing": ";".join(r.identity_diff or []),
             "counted": str(r.counted.path), "compared_with": str(r.other.path)} for r in reps]
