"""The runs a report reads: every ``results.json`` under a folder, sorted into finished, unfinished and skipped.

:func:`find_runs` never raises for a broken or half-written run: it lists it, with the reason, so the
report can say what it left out. :class:`Run` is one results record; its properties are the only
place that knows the record's fields (:mod:`mope.results` names its format and file).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from mope.results import FORMAT, RESULTS_FILE, episode_outcomes

#: Row order of the tables and figures (methods not listed follow, sorted).
METHOD_ORDER = ("finetune", "joint", "er", "ewc", "owl", "owl (oracle)", "pen", "mope")


@dataclass
class Run:
    """One ``results.json``: a continual run (finished or not) and/or case-generalization iterations."""

    path: Path
    data: dict

    @property
    def protocol(self) -> str:
        """The evaluation protocol (``heldout`` for records from before the key existed)."""
        return str(self.data.get("protocol") or "heldout")

    @property
    def setting(self) -> tuple[str, str, str]:
        """(experiment, backend, task order): runs of one setting share a table. A protocol other
        than ``heldout`` is part of the experiment's name (``scenario_adaptation [paper protocol]``)."""
        d = self.data
        experiment = str(d.get("experiment", "default"))
        if self.protocol != "heldout":
            experiment = f"{experiment} [{self.protocol} protocol]"
        return experiment, str(d.get("backend", "?")), str(d.get("task_order", "custom"))

    @property
    def expert_tasks(self) -> list[str]:
        """The task each of MoPE's experts was added for, expert 0 first: a case-generalization record
        (one with a ``stream``) continues the stream's experts, one more per iteration."""
        stream = (self.data.get("stream") or {}).get("tasks") or []
        return [str(t) for t in stream] + [str(t) for t in self.tasks]

    def episode_records(self, task: int) -> dict[str, list[dict]] | None:
        """Per scenario, the records of the episodes evaluated after task ``task`` in play order
        (held-out seed, outcome flags, return; OWL's ``head``), from the run folder's
        ``episodes_task_<task>.json`` (``None`` when the file is not there or unreadable)."""
        data = self._folder_json(f"episodes_task_{task}.json")
        return {s: rows for s, rows in data.items() if isinstance(rows, list)} if isinstance(data, dict) else None

    def episodes(self, task: int) -> dict[str, dict[int, bool]] | None:
        """Per scenario, the success of each evaluated episode seed after task ``task`` (from
        :meth:`episode_records`; ``None`` when the file is not there)."""
        data = self.episode_records(task)
        return None if data is None else {s: episode_outcomes(rows) for s, rows in data.items()}

    def iteration_episodes(self, k: int) -> dict[int, bool] | None:
        """The success of each held-out episode seed that case-generalization iteration ``k``'s policy played, from
        the run folder's ``episodes_iter_<k>.json`` (``None`` when the file is not there or unreadable)."""
        data = self._folder_json(f"episodes_iter_{k}.json")
        return episode_outcomes(data) if isinstance(data, list) else None

    def final_episodes(self) -> dict[str, dict[int, bool]] | None:
        """Per scenario, the success of each episode seed the final policy played: the episodes evaluated after
        the last task (``episodes_task_<T-1>.json``) or, for a case-generalization run, those of its last
        iteration (``episodes_iter_<T>.json``: iteration ``k`` is the policy after task ``k − 1``, and its one
        evaluation scenario is the final row's); ``None`` when neither file is there."""
        data = self.episodes(len(self.tasks) - 1)
        if data is None and self.data.get("iterations"):
            scenarios = self.data.get("eval_scenarios") or []
            last = self.iteration_episodes(len(self.tasks))
            if last is not None and len(scenarios) == 1:
                data = {str(scenarios[0]): last}
        return data

    def _folder_json(self, name: str) -> Any:
        """A JSON file of the run folder, parsed (``None`` when it is not there or unreadable)."""
        try:
            return json.loads((Path(self.path).parent / name).read_text())
        except (OSError, ValueError):
            return None

    @property
    def base_method(self) -> str:
        """The method a labelled run ran (``method``; :attr:`method` is its ``label`` where it has one)."""
        return str(self.data.get("method", "?"))

    @property
    def is_variant(self) -> bool:
        """Whether the run is a labelled variant of its method (its ``label`` is not its method)."""
        return self.method != self.base_method

    @property
    def archived(self) -> dict | None:
        """Where an archived record came from (its ``archived`` key, e.g. a record transcribed from
        a results page after its run folder was lost); ``None`` for a run's own record."""
        a = self.data.get("archived")
        return a if isinstance(a, dict) else None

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
        return float_matrix((self.data.get("matrices") or {}).get("success"), len(self.tasks), len(self.eval_scenarios))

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
        R = self.success()
        if self.data.get("complete") is True and len(R) and not np.isnan(R[-1]).any():
            return None  # a test-time row (`continual.eval.episodes=0`) evaluates the last task only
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
    #: (counted, found again): a finished run of the same setting, method and seed found a second time
    #: (skipped from the tables; :mod:`mope.report.reproduce` compares the two), or an unfinished run
    #: beside the finished one of its setting, method and seed.
    repeats: list[tuple[Run, Run]] = field(default_factory=list)

    @property
    def recorded(self) -> list[Run]:
        """The finished and the case-generalization runs, each once: the runs a report keeps records of."""
        return list({id(r): r for r in [*self.finished, *self.iterations]}.values())


def float_matrix(rows, T: int, J: int) -> np.ndarray:
    """A results matrix as a ``(T, J)`` float array.

    Args:
        rows: the stored rows (``None`` for a row or entry not evaluated yet; extra entries are cut).
        T, J: the number of tasks and of evaluation scenarios.

    Returns:
        The matrix, ``nan`` where an entry is missing or not a number.
    """
    out = np.full((T, J), np.nan)
    for t, row in enumerate(rows or []):
        if t >= T or row is None:
            continue
        for j, x in enumerate(row[:J]):
            if isinstance(x, (int, float)) and not isinstance(x, bool):
                out[t, j] = float(x)
    return out


def as_folders(folder: str | Path | Sequence[str | Path]) -> list[Path]:
    """One folder or several, as a list of paths in the order given."""
    return [Path(folder)] if isinstance(folder, (str, Path)) else [Path(f) for f in folder]


def find_runs(folder: str | Path | Sequence[str | Path], exclude: Iterable[str | Path] = ()) -> Collection:
    """Reads every ``results.json`` under ``folder``; never raises for a broken or half-written run.

    Args:
        folder: where to search, recursively; or several folders, searched in the order given (a
            live ``runs/`` folder before the ``records/`` archive of a committed report, so a run
            that is in both counts once, from the live folder).
        exclude: folders to leave out (the report's own output folder).

    Returns:
        The runs, sorted by setting, method and seed; duplicates of a (setting, method, seed)
        after the first are skipped.
    """
    folders = as_folders(folder)
    excluded = [Path(e).resolve() for e in exclude]
    found = Collection()
    seen: dict[tuple, Run] = {}
    paths = [p for f in folders for p in sorted(f.rglob(RESULTS_FILE))]
    for path in dict.fromkeys(paths):  # a folder inside another given one is read once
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
            found.skipped.append((path, f"same experiment/backend/order/method/seed as {seen[key].path}"))
            found.repeats.append((seen[key], run))
            continue
        seen[key] = run
        found.finished.append(run)
    for run in found.unfinished:
        key = (*run.setting, run.method, run.seed)
        if key in seen:
            found.repeats.append((seen[key], run))
    for ckpt in sorted(c for f in folders for c in f.rglob("checkpoints")):
        if ckpt.is_dir() and not (ckpt.parent / RESULTS_FILE).exists() and not any(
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

