"""The report's statistics: per method, the mean and Student-t interval over seeds of each number it shows.

Final success per scenario and the CL metrics (Table 1's :class:`Row`), mean success matrices, and the
success per case-generalization iteration (Fig. 4). Everything here is computed from :class:`Run`
records; nothing is drawn or written.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy import stats

from mope.metrics import cl_metrics, t_confidence_interval
from mope.report.runs import Run, float_matrix, method_rank

#: Per-run metrics of the table: (results.json key, column title).
CL_COLUMNS = (("cl/final_success", "average"), ("cl/forgetting", "forgetting"), ("cl/bwt", "BWT"),
              ("cl/fwt", "FWT"))
#: What a table shows where a number is undefined.
DASH = "—"


@dataclass
class Stat:
    """Mean and confidence interval of one quantity over seeds (``nan`` interval for one seed)."""

    mean: float
    low: float
    high: float
    n: int

    @classmethod
    def of(cls, values: Sequence[float], confidence: float = 0.95) -> "Stat":
        """The statistic of ``values`` (one per seed); ``None`` and non-finite values are left out."""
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
        """``mean ± half`` for a table cell; ``(n=1)`` with one seed, a dash with none."""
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
    mats = [float_matrix((r.data.get("matrices") or {}).get(key), len(r.tasks), len(r.eval_scenarios)) for r in runs]
    if len(mats) < 2:
        return mats[0], np.full_like(mats[0], np.nan), np.full_like(mats[0], np.nan)
    return t_confidence_interval(np.stack(mats), axis=0)


def iteration_stats(runs: Sequence[Run], confidence: float = 0.95) -> dict[str, dict[int, Stat]]:
    """Fig. 4's data: per method and iteration, the success (%) over seeds."""
    values: dict[str, dict[int, list[float]]] = {}
    for run in runs:
        for it in run.data.get("iterations") or []:
            if isinstance(it, dict) and isinstance(it.get("success"), (int, float)) and "iteration" in it:
                values.setdefault(run.method, {}).setdefault(int(it["iteration"]), []).append(100 * float(it["success"]))
    return {m: {k: Stat.of(v, confidence) for k, v in sorted(its.items())}
            for m, its in sorted(values.items(), key=lambda kv: method_rank(kv[0]))}


def labeler_stat(runs: Sequence[Run], confidence: float = 0.95) -> Stat:
    """Fig. 4's reference: the labeler's own success (%) on the runs' held-out episodes (``labeler_eval``), over the
    runs that measured it (a deterministic labeler gives every run of a folder the same figure)."""
    return Stat.of([100 * float(r.data["labeler_eval"]["success"]) for r in runs
                    if isinstance(r.data.get("labeler_eval"), dict)
                    and isinstance(r.data["labeler_eval"].get("success"), (int, float))], confidence)


def paired_difference(reference: Sequence[Run], other: Sequence[Run], scenarios: Sequence[str],
                      confidence: float = 0.95) -> tuple[list, dict[str, Stat]]:
    """``reference − other`` in final success (%), paired by seed: per scenario and their average.

    A seed counts only where both methods finished it, so the difference holds the seed's shared
    draws (policy initialisation, evaluation episodes) fixed and its interval is the interval of the
    per-seed differences (Student t over the paired seeds).

    Returns:
        The paired seeds, and ``{scenario: Stat, ..., "average": Stat}``.
    """
    ref = {r.seed: r for r in reference}
    oth = {r.seed: r for r in other}
    seeds = sorted(set(ref) & set(oth), key=str)
    out = {}
    for s in scenarios:
        out[s] = Stat.of([100 * (final_success(ref[k], s) - final_success(oth[k], s)) for k in seeds], confidence)
    avg = [100 * (np.nanmean([final_success(ref[k], s) for s in scenarios])
                  - np.nanmean([final_success(oth[k], s) for s in scenarios])) for k in seeds]
    out["average"] = Stat.of(avg, confidence)
    return seeds, out


@dataclass
class EpisodePairs:
    """``reference − other`` on the very same held-out episodes, over the seeds where both runs kept
    their final episodes (:meth:`Run.final_episodes`); every number in points of final success.

    Attributes:
        seeds: the seeds used (both runs finished and recorded their final episodes).
        episodes: paired episodes per seed, summed over the scenarios (the fewest of any seed).
        mean: mean over those seeds of the per-seed difference in average final success.
        low, high: percentile interval of a two-level bootstrap: seeds drawn with replacement, then
            each drawn seed's episodes drawn with replacement, per scenario and in pairs (both
            methods keep the episode they played on the same map and traffic).
        episode_se: standard error of one seed's difference that comes from its finite episodes
            alone (root mean square over the seeds).
        seed_sd: the seed-to-seed standard deviation of the difference beyond that episode noise
            (``sqrt(max(0, var over seeds − episode_se²))``): what more episodes cannot remove.
        seeds_needed: the fewest seeds for which the Student-t interval of a difference of this
            mean and this spread (episodes per seed as here) would exclude 0; ``None`` when the
            mean is 0 or there are fewer than two seeds. A planning figure, not a result.
    """

    seeds: list
    episodes: int
    mean: float
    low: float
    high: float
    episode_se: float
    seed_sd: float
    seeds_needed: int | None


def seeds_needed(mean: float, sd: float, confidence: float = 0.95, most: int = 10_000) -> int | None:
    """The fewest seeds (≥ 2) for which a Student-t interval of a mean difference ``mean`` with
    seed-to-seed standard deviation ``sd`` would exclude 0; ``None`` for a zero or undefined mean, or
    beyond ``most``. A planning figure: it takes today's mean and spread as if they were known."""
    if not np.isfinite(mean) or mean == 0 or not np.isfinite(sd):
        return None
    return next((n for n in range(2, most + 1)
                 if stats.t.ppf(0.5 + confidence / 2, df=n - 1) * sd / math.sqrt(n) < abs(mean)), None)


def paired_episodes(reference: Sequence[Run], other: Sequence[Run], scenarios: Sequence[str],
                    confidence: float = 0.95, n_resamples: int = 10_000, rng_seed: int = 0) -> EpisodePairs | None:
    """The difference ``reference − other`` paired by seed *and* by episode, with a bootstrap over
    seeds × episodes and the split of its spread into episode noise and seed-to-seed variation.

    Both methods of one seed play the same held-out episodes (the evaluation seeds do not depend on
    the method), so an episode's outcome difference is paired. A seed counts where both runs kept
    their final episodes for every scenario and share at least one episode seed in each; ``None``
    when no seed does.
    """
    ref = {r.seed: r for r in reference}
    oth = {r.seed: r for r in other}
    diffs: dict = {}
    for k in sorted(set(ref) & set(oth), key=str):
        a, b = ref[k].final_episodes(), oth[k].final_episodes()
        if not a or not b or any(s not in a or s not in b for s in scenarios):
            continue
        per = {}
        for s in scenarios:
            common = sorted(set(a[s]) & set(b[s]))
            if not common:
                break
            per[s] = np.array([float(a[s][e]) - float(b[s][e]) for e in common])
        if len(per) == len(scenarios):
            diffs[k] = per
    if not diffs:
        return None
    seeds = list(diffs)
    S = len(scenarios)
    per_seed = np.array([np.mean([d.mean() for d in diffs[k].values()]) for k in seeds])
    # Episode noise of one seed's average: the scenarios' means are independent, each with var/n.
    se2 = np.array([sum(d.var(ddof=1) / d.size if d.size > 1 else 0.0 for d in diffs[k].values()) / S ** 2
                    for k in seeds])
    K = len(seeds)
    rng = np.random.default_rng(rng_seed)
    # Every (resample, slot) gets its own episode draw of the seed in that slot: an episode resample
    # of a seed is a multinomial draw over its distinct outcome differences (-1, 0, 1).
    means = np.zeros((K, n_resamples, K))
    for i, k in enumerate(seeds):
        for d in diffs[k].values():
            values, counts = np.unique(d, return_counts=True)
            draws = rng.multinomial(d.size, counts / d.size, size=(n_resamples, K))
            means[i] += draws @ values / d.size / S
    pick = rng.integers(0, K, size=(n_resamples, K))
    boot = 100 * means[pick, np.arange(n_resamples)[:, None], np.arange(K)[None, :]].mean(axis=1)
    alpha = (1 - confidence) / 2
    low, high = np.quantile(boot, [alpha, 1 - alpha])
    mean = 100 * float(per_seed.mean())
    episode_se = 100 * float(np.sqrt(se2.mean()))
    if K > 1:
        sd = 100 * float(per_seed.std(ddof=1))
        seed_sd = float(np.sqrt(max(0.0, sd ** 2 - episode_se ** 2)))
        needed = seeds_needed(mean, sd, confidence)
    else:
        seed_sd, needed = math.nan, None
    return EpisodePairs(seeds, int(min(sum(d.size for d in diffs[k].values()) for k in seeds)), mean,
                        float(low), float(high), episode_se, seed_sd, needed)


def sign_test(won: int, lost: int) -> float:
    """The two-sided exact sign test of ``won`` against ``lost`` paired outcomes (ties left out): the chance of a
    split at least this uneven if either side wins each untied pair with chance 1/2; 1.0 with no untied pair."""
    return float(stats.binomtest(won, won + lost).pvalue) if won + lost else 1.0


@dataclass
class IterationPairs:
    """One case-generalization iteration of a variant run against its base run, episode by episode."""

    iteration: int
    #: Held-out episode seeds both runs played at this iteration.
    episodes: int
    #: Success of each run over those episodes (fractions).
    variant: float
    base: float
    #: Episodes the variant succeeded in and the base did not, and the reverse.
    won: int
    lost: int
    p: float


def paired_iterations(base: Run, variant: Run) -> list[IterationPairs]:
    """``variant`` against ``base`` at every iteration both recorded, paired by held-out episode seed (from their
    ``episodes_iter_<k>.json``); iterations where either file is missing or they share no episode are left out."""
    ks = sorted({int(it["iteration"]) for r in (base, variant) for it in r.data.get("iterations") or []
                 if isinstance(it, dict) and "iteration" in it})
    rows = []
    for k in ks:
        a, b = variant.iteration_episodes(k), base.iteration_episodes(k)
        common = sorted(set(a or ()) & set(b or ()))
        if not common:
            continue
        won = sum(a[e] and not b[e] for e in common)
        lost = sum(b[e] and not a[e] for e in common)
        rows.append(IterationPairs(k, len(common), float(np.mean([a[e] for e in common])),
                                   float(np.mean([b[e] for e in common])), won, lost, sign_test(won, lost)))
    return rows
