"""The stream core: the results record every stream loop writes, its run identity and checkpoints.

Both stream loops, the scenario-adaptation loop (:mod:`mope.continual`) and case generalization
(:mod:`mope.case_generalization`), keep a run folder (``continual.out_dir``) of the same shape:

* ``results.json``: a :class:`Results` record (format :data:`FORMAT`), rewritten after every task or
  iteration; :mod:`mope.report` reads it.
* ``checkpoints/<stem>_<i>.pt`` (:class:`Checkpoints`): the learner's state after task / iteration
  ``i`` and the results record of that moment, tensors and plain data only (loaded with
  ``weights_only=True``: a planted file cannot run code). A checkpoint is written before
  ``results.json``, so a kill between the two loses nothing: the rerun rebuilds the record from it.
* the run's *identity*: the config that decides its results, stored in the record and in every
  checkpoint; :func:`check_same_run` refuses to resume a folder another config wrote.

The learner's state inside a checkpoint (policy, method, replay) is built by
:mod:`mope.stream_state`. This module imports no torch at import time (the report reads
:data:`FORMAT` and :data:`RESULTS_FILE` from it).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
from omegaconf import DictConfig

from mope.config import ConfigError, to_container
from mope.errors import CheckpointError
from mope.io import to_json

#: The ``format`` field of every ``results.json`` a stream loop writes.
FORMAT = "mope-continual-v1"
#: The file name of the record inside a run folder (``continual.out_dir``).
RESULTS_FILE = "results.json"
#: The format of a checkpoint (tensors and plain data only, loaded with ``weights_only=True``).
CHECKPOINT_FORMAT = "mope-continual-checkpoint-v2"
#: The folder of the checkpoints inside a run folder.
CHECKPOINTS_DIR = "checkpoints"
#: The outcomes an evaluation records per scenario: the record's ``matrices`` (rows: after task t;
#: columns: evaluation scenario j) and a case-generalization iteration's row.
OUTCOMES = ("success", "crash", "out_of_road", "timeout", "route_completion", "return_")
#: Keys of :class:`Results` that only some records hold; ``to_dict`` leaves them out while ``None``.
OPTIONAL_KEYS = ("final_eval_episodes", "eval_offset", "protocol", "iterations", "stream", "renders", "labeler_eval",
                 "experts")


# ------------------------------------------------------------------------------ the results record
@dataclass(kw_only=True)
class Results:
    """One ``results.json``; the fields are its keys, in the order they are written.

    The scenario-adaptation loop fills ``final_eval_episodes`` and ``eval_offset``; case
    generalization fills ``iterations`` and ``stream`` (and ``renders`` in its final record). Keys a
    record holds beyond these fields are kept in ``extra`` and written after them.
    """

    format: str = FORMAT
    complete: bool
    method: str
    label: str
    #: Episodes per scenario of the evaluation after the last task (scenario adaptation only).
    final_eval_episodes: int | None = None
    #: The first held-out seed index evaluated (scenario adaptation only).
    eval_offset: int | None = None
    policy: str
    seed: int
    backend: str
    tasks: list[str]
    task_order: str
    experiment: str
    #: The evaluation protocol (``conf/protocol``: ``heldout`` or ``paper``); absent in older records.
    protocol: str | None = None
    eval_scenarios: list[str]
    eval_episodes: int
    #: Per outcome (``success``, ``crash``…): rows after task t, columns eval scenario j, ``None``: not run.
    matrices: dict[str, list[list[float | None]]]
    #: ``{"success": [per scenario]}`` before the first task, or ``None``.
    initial: dict[str, list[float]] | None
    metrics: dict[str, float | None]
    gates: dict[str, list[dict[str, Any]]]
    task_stats: list[dict[str, Any]]
    #: Case generalization: one row per iteration (Fig. 4).
    iterations: list[dict[str, Any]] | None = None
    #: Case generalization: where the stream it started from is and how it ended.
    stream: dict[str, Any] | None = None
    identity: dict[str, Any]
    #: Case generalization: the Fig. 7 renders (final record only).
    renders: list[dict[str, Any]] | None = None
    #: Case generalization: the labeler itself on the same held-out episodes as every iteration (its outcome rates,
    #: ``episodes``, ``wall_seconds``; Fig. 4's reference line); absent in older records and with
    #: ``case_generalization.eval_labeler=false``.
    labeler_eval: dict[str, Any] | None = None
    #: Per task scenario, the expert its dataset came from (:func:`mope.experts.datasets.expert_record`:
    #: dataset key, expert sha256, the expert's quoted held-out success); absent in older records.
    experts: dict[str, dict[str, Any]] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The record as ``results.json`` holds it (the optional keys only where set).

        Returns:
            A dict of the fields in order (sharing their values, not copies), then ``extra``.
        """
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "extra" or (f.name in OPTIONAL_KEYS and value is None):
                continue
            out[f.name] = value
        return {**out, **self.extra}

    def to_json(self) -> str:
        """The text of ``results.json`` (NaN / inf written as ``null``)."""
        return to_json(self.to_dict(), indent=1)

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "the results record", fix: str = "") -> Results:
        """Reads back what :meth:`to_dict` gave.

        Args:
            data: a parsed ``results.json`` (or the record of a checkpoint).
            source: names the record in the error message.
            fix: what to do about a bad record, appended to the error message.

        Raises:
            CheckpointError: when a key every record holds is missing.
        """
        names = [f.name for f in fields(cls) if f.name != "extra"]
        required = [f.name for f in fields(cls) if f.name not in (*OPTIONAL_KEYS, "extra", "format")]
        missing = [k for k in required if k not in data]
        if missing:
            raise CheckpointError(f"{source} is not a complete results record (missing {', '.join(missing)})"
                                  + (f"; {fix}" if fix else ""))
        return cls(**{k: v for k, v in data.items() if k in names},
                   extra={k: v for k, v in data.items() if k not in names})

    @classmethod
    def from_json(cls, text: str, source: str = "the results record") -> Results:
        """Parses the text :meth:`to_json` wrote (see :meth:`from_dict`)."""
        return cls.from_dict(json.loads(text), source)

    @classmethod
    def read(cls, path: Path) -> Results | None:
        """A ``results.json`` as a record (``None`` when there is none).

        Raises:
            CheckpointError: naming the file when it is not valid JSON, not a record, or misses keys.
        """
        data = read_results(path)
        if data is None:
            return None
        return cls.from_dict(data, str(path), f"delete it: rerunning rebuilds it from {path.parent / CHECKPOINTS_DIR}")


def read_results(path: Path) -> dict | None:
    """A ``results.json`` as plain data (``None`` when there is none).

    Raises:
        CheckpointError: naming the file when it is not valid JSON, with what to do.
    """
    if not path.is_file():
        return None
    try:
        prev = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path} is not valid JSON ({exc}); delete it: rerunning rebuilds it from "
                              f"{path.parent / CHECKPOINTS_DIR} (or starts over if there are none)") from exc
    if not isinstance(prev, dict):
        raise CheckpointError(f"{path} does not hold a results record; delete it: rerunning rebuilds it from "
                              f"{path.parent / CHECKPOINTS_DIR}")
    return prev


def matrix_rows(m: np.ndarray) -> list[list[float | None]]:
    """A matrix as the record stores it: nested lists, ``nan`` (not run yet) as ``None``."""
    return [[None if math.isnan(x) else x for x in row] for row in m.tolist()]


def matrix_array(rows: Sequence[Sequence[float | None]]) -> np.ndarray:
    """The inverse of :func:`matrix_rows`: a float array with ``None`` as ``nan``."""
    return np.asarray([[np.nan if x is None else x for x in row] for row in rows], dtype=float)


# ---------------------------------------------------------------------------------- run identity
def output_dir(cfg: DictConfig, run_dir: Path) -> Path:
    """The run's result folder: ``continual.out_dir`` (deterministic, so reruns resume) or the run dir."""
    return Path(cfg.continual.out_dir) if cfg.continual.get("out_dir") else Path(run_dir)


#: Keys added after run folders were written, per config section, with the value that behaves as
#: the code did before them: left out of the identity at that value, so those folders still resume
#: (and a run with another value is a new run). ``policy.gate_structure`` arrived in session 12 (the
#: softmax gate is what came before), ``policy.route_threshold`` in session 13, ``continual.trained_from``
#: in session 14, ``method.scale_steps`` (joint) in session 23.
LATER_KEYS: dict[str, dict[str, Any]] = {
    "continual": {"ema_decay": None, "trained_from": None},
    "method": {"scale_steps": False},
    "policy": {"gate_structure": "softmax", "route_threshold": None, "zero_init_output": True},
}


#: Fields added later *inside* identity entries, with the value that behaves as the code did before them; both a
#: stored identity and today's are compared without them at that value (:func:`comparable_identity`), so folders
#: written before a field existed still resume and check. The scripted labeler's rule (``labeler_rule``, fields of
#: :class:`mope.envs.yielding.GapAcceptance`) gained ``roundabout_right_lane`` in session 43, ``rear_guard`` in
#: session 44 and ``right_lane_from_entry`` in session 44 (0 = off for each); ``case_generalization`` gained
#: ``labeler_min_speed`` in session 45 (null = keep every labeler state) and ``earlier_iterations`` in session 46
#: (``reservoir`` = Algorithm 1's sample of history only).
LATER_IDENTITY_FIELDS: dict[str, dict[str, Any]] = {
    "labeler_rule": {"roundabout_right_lane": 0.0, "rear_guard": 0.0, "right_lane_from_entry": 0.0},
    "case_generalization": {"labeler_min_speed": None, "earlier_iterations": "reservoir"},
}


def comparable_identity(identity: dict[str, Any]) -> dict[str, Any]:
    """``identity`` without the :data:`LATER_IDENTITY_FIELDS` at their earlier behaviour (the form two identities are
    compared in)."""
    out = dict(identity)
    for key, later in LATER_IDENTITY_FIELDS.items():
        if isinstance(out.get(key), dict):
            out[key] = _without_earlier(out[key], later)
    return out


def _without_earlier(values: dict[str, Any], later: dict[str, Any]) -> dict[str, Any]:
    """``values`` without the keys of ``later`` that hold the value ``later`` gives them."""
    return {k: v for k, v in values.items() if not (k in later and v == later[k])}


def _without_later_keys(section: str, values: dict[str, Any]) -> dict[str, Any]:
    return _without_earlier(values, LATER_KEYS.get(section, {}))


def learner_identity(cfg: DictConfig) -> dict[str, Any]:
    """The identity entries of what the learner is and how it trains, the same for every stream loop:
    ``method``, ``policy``, ``replay`` and ``continual`` (without ``out_dir`` and ``progress``, which
    do not change results, nor the :data:`LATER_KEYS` at their earlier behaviour)."""
    continual = {k: v for k, v in to_container(cfg.continual).items() if k not in ("out_dir", "progress")}
    return {"method": _without_later_keys("method", to_container(cfg.method)),
            "policy": _without_later_keys("policy", to_container(cfg.policy)),
            "replay": to_container(cfg.replay), "continual": _without_later_keys("continual", continual)}


def dataset_keys(cfg: DictConfig, tasks) -> dict[str, str]:
    """Each task's dataset key (:func:`mope.experts.datasets.dataset_path`): it changes with the dataset
    settings, the scenario, the env and the expert, so a run never resumes on other data."""
    from mope.experts.datasets import dataset_path

    return {str(name): dataset_path(cfg, str(name)).name for name in tasks}


def check_identity(path: Path, prev: dict | None, identity: dict) -> None:
    """Refuses a file (``path``) whose stored identity ``prev`` is not ``identity``.

    Both are compared as :func:`comparable_identity` gives them.

    Raises:
        ConfigError: naming ``path`` and the identity keys that differ (``prev`` ``None``: passes).
    """
    if prev is None:
        return
    prev, now = comparable_identity(prev), comparable_identity(json.loads(json.dumps(identity)))
    if prev != now:
        diff = sorted(k for k in set(prev) | set(now) if prev.get(k) != now.get(k))
        raise ConfigError(
            f"{path} was written by a run with a different config (differs in: {', '.join(diff)}); "
            "set `continual.out_dir` to a new folder, or delete that folder to start over")


def check_same_run(out: Path, identity: dict) -> None:
    """Refuses to resume a folder whose ``results.json`` a different config wrote (it would mix two
    runs' results); a folder without one passes.

    Raises:
        ConfigError: see :func:`check_identity`.
        CheckpointError: when ``results.json`` is unreadable (see :func:`read_results`).
    """
    path = out / RESULTS_FILE
    prev = read_results(path)
    if prev is not None:
        check_identity(path, prev.get("identity"), identity)


# ----------------------------------------------------------------------------------- checkpoints
def load_checkpoint(path: Path, identity: dict | None = None) -> dict:
    """A checkpoint of :data:`CHECKPOINT_FORMAT` (``weights_only``), checked to be of the run ``identity``.

    Raises:
        CheckpointError: naming the file when it is unreadable, holds code, or is of another format.
        ConfigError: when it was written by a run with another config.
    """
    from mope import safe_io  # imports torch

    fix = (f"delete it (and any later task_*.pt / iter_*.pt) to resume from the one before, or delete "
           f"{path.parent.parent} to start over (a checkpoint from a mope before tensor-only checkpoints "
           "cannot be resumed)")
    state = safe_io.load(path, "checkpoint", fix)
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        got = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(f"checkpoint {path} has format {got!r}, not {CHECKPOINT_FORMAT!r}; {fix}")
    if identity is not None:
        check_identity(path, json.loads(state["identity"]), identity)
    return state


def save_checkpoint(path: Path, **state: Any) -> None:
    """Writes a checkpoint (tensors and plain data, atomically; see :func:`load_checkpoint`)."""
    from mope import safe_io  # imports torch

    safe_io.save(path, {"format": CHECKPOINT_FORMAT, **state}, what=path.name)


@dataclass(frozen=True)
class Checkpoints:
    """The checkpoints of one stream loop: ``<folder>/<stem>_<i>.pt`` for i = 0, 1, …

    Args:
        folder: the checkpoint folder (``<run folder>/checkpoints``).
        stem: ``task`` (scenario adaptation) or ``iter`` (case generalization).
    """

    folder: Path
    stem: str

    def path(self, i: int) -> Path:
        """The checkpoint file of task / iteration ``i``."""
        return self.folder / f"{self.stem}_{i}.pt"

    def last_finished(self, n: int) -> int:
        """Where a rerun resumes: the last ``i < n`` such that checkpoints ``0 … i`` all exist (−1: none)."""
        done = -1
        for i in range(n):
            if not self.path(i).is_file():
                break
            done = i
        return done

    def load(self, i: int, identity: dict | None = None) -> dict:
        """Checkpoint ``i`` (see :func:`load_checkpoint`)."""
        return load_checkpoint(self.path(i), identity)

    def save(self, i: int, **state: Any) -> None:
        """Writes checkpoint ``i`` (see :func:`save_checkpoint`), creating the folder if needed."""
        save_checkpoint(self.path(i), **state)


def episode_outcomes(details: Iterable[dict[str, Any]]) -> dict[int, bool]:
    """Per held-out seed, whether the episode succeeded, from per-episode records
    (:func:`mope.eval.episode_details`: ``episodes_task_<t>.json``, an expert's ``eval.json``);
    records without a seed or an outcome are skipped."""
    return {int(e["seed"]): bool(e["success"]) for e in details if "seed" in e and "success" in e}
