"""The imitation ceiling (``+experiment=imitation_ceiling``): behaviour cloning against the expert it clones.

Per backend, protocol and scenario, the expert's success under that protocol (its ``eval.json``, or
``eval-<protocol>.json``) beside one-task and joint BC, with their ratios to the expert.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

from mope.experts.checkpoint import eval_file_name
from mope.report.runs import Run
from mope.report.stats import DASH, Stat, final_success
from mope.results import episode_outcomes

#: The repository's shipped experts (``experts/<backend>/<scenario>/eval.json``).
SHIPPED_EXPERTS = Path(__file__).resolve().parents[2] / "experts"


def expert_eval(backend: str, scenario: str, root: Path = SHIPPED_EXPERTS, protocol: str = "heldout") -> dict | None:
    """The shipped expert's quote under ``protocol``: ``eval.json`` or ``eval-<protocol>.json``
    (``None`` where there is none)."""
    path = Path(root) / backend / scenario / eval_file_name(protocol)
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def run_expert(run: Run, scenario: str, experts_root: Path = SHIPPED_EXPERTS) -> tuple[str | None, dict | None]:
    """``(sha256, quote)`` of the expert ``run``'s dataset of ``scenario`` came from: the run's own
    record (``results.json``'s ``experts``, since session 8), else, for older records, the shipped
    expert's ``eval.json``. ``quote`` holds ``success``, ``episodes``, ``eval_seeds`` (or is ``None``)
    and is always one of the run's own protocol: a record that quotes another protocol (the runs
    under ``protocol=paper`` before session 10 kept the held-out quote) gives way to the shipped
    expert's ``eval-<protocol>.json`` where that quotes the same file."""
    backend = run.setting[1]
    rec = (run.data.get("experts") or {}).get(scenario)
    if rec is None:
        ev = expert_eval(backend, scenario, experts_root, run.protocol)
        return (ev.get("policy_sha256") if ev else None), ev
    sha = rec.get("expert_sha256")
    if rec.get("success") is not None and rec.get("protocol", "heldout") == run.protocol:
        return sha, rec
    ev = expert_eval(backend, scenario, experts_root, run.protocol)
    return sha, (ev if ev is not None and ev.get("policy_sha256") == sha else None)


def expert_outcomes(backend: str, scenario: str, sha: str | None, protocol: str = "heldout",
                    root: Path = SHIPPED_EXPERTS) -> dict[int, bool] | None:
    """Per held-out seed, whether the shipped expert ``sha`` succeeded, from its quote's
    ``episodes_detail`` under ``protocol`` (``None`` when the quote is of another file or has none,
    as quotes written before session 11 do)."""
    ev = expert_eval(backend, scenario, root, protocol)
    if not ev or sha is None or ev.get("policy_sha256") != sha or not ev.get("episodes_detail"):
        return None
    return episode_outcomes(ev["episodes_detail"])


def _bc_seeds(runs: Sequence[Run], scenario: str) -> set[int] | None:
    """The held-out seeds the final evaluation of ``runs`` played on ``scenario`` (their union;
    ``None`` if a run's ``episodes_task_<t>.json`` is missing)."""
    seeds: set[int] = set()
    for r in runs:
        eps = r.episodes(len(r.tasks) - 1)
        if not eps or scenario not in eps:
            return None
        seeds |= set(eps[scenario])
    return seeds


def _expert_text(quote: dict | None) -> tuple[str, float | None]:
    if quote is None:
        return DASH, None
    e = 100 * float(quote["success"])
    seeds = quote.get("eval_seeds")
    return (f"{e:.1f} ({quote.get('episodes', '?')}, {seeds[0]}–{seeds[1] - 1})" if seeds else f"{e:.1f}"), e


def ceiling_markdown(runs: Sequence[Run], confidence: float = 0.95, experts_root: Path = SHIPPED_EXPERTS) -> str:
    """The imitation ceiling (``+experiment=imitation_ceiling``): per backend and scenario, the
    expert's held-out success beside one-task BC (runs whose stream is that scenario alone) and joint
    BC (the last row of runs on a stream of several scenarios), with their ratios to the expert.
    Each run is set against the expert its own dataset came from (:func:`run_expert`): runs of
    different experts get rows of their own, named by the expert's sha256 prefix."""
    lines = []
    for backend, protocol in sorted({(r.setting[1], r.protocol) for r in runs}, key=lambda bp: (bp[0], bp[1] != "heldout", bp[1])):
        mine = [r for r in runs if (r.setting[1], r.protocol) == (backend, protocol)]
        # the stream's order (the longest run's tasks first), then any scenario only one-task runs have
        scenarios = list(dict.fromkeys(s for r in sorted(mine, key=lambda r: -len(r.tasks)) for s in r.tasks))
        variants = list(dict.fromkeys(r.method for r in mine))  # one row per label (a lever's setting)
        title = backend if protocol == "heldout" else f"{backend}, {protocol} protocol"
        lines += [f"**{title}**", "",
                  "| scenario | variant | expert (episodes, seeds) | expert on BC's episodes | one-task BC | one-task / expert | joint BC | joint / expert |",
                  "|---|---|---|---:|---|---:|---|---:|"]
        for s in scenarios:
            on_s = [r for r in mine if s in r.tasks]
            experts = {r.path: run_expert(r, s, experts_root) for r in on_s}
            shas = list(dict.fromkeys(sha for sha, _ in experts.values()))
            for sha in shas:
                quote = next(q for h, q in experts.values() if h == sha)
                expert_txt, quoted = _expert_text(quote)
                outcomes = expert_outcomes(backend, s, sha, protocol, experts_root)
                for v in variants:
                    own = [r for r in on_s if r.method == v and experts[r.path][0] == sha]
                    one = Stat.of([100 * final_success(r, s) for r in own if r.tasks == [s]], confidence)
                    joint = Stat.of([100 * final_success(r, s) for r in own if len(r.tasks) > 1], confidence)
                    if one.n == 0 and joint.n == 0:
                        continue
                    # the ratios are to the expert on the BC runs' own episodes where its quote has them
                    seeds = _bc_seeds(own, s) if outcomes else None
                    if seeds and seeds <= outcomes.keys():
                        e = 100 * sum(outcomes[k] for k in seeds) / len(seeds)
                        same_txt = f"{e:.1f} ({len(seeds)})"
                    else:
                        e, same_txt = quoted, DASH
                    ratio = lambda st, e=e: DASH if st.n == 0 or not e else f"{st.mean / e:.2f}"  # noqa: E731
                    name = v if len(shas) == 1 else f"{v} · expert {(sha or 'unknown')[:8]}"
                    lines.append(f"| {s} | {name} | {expert_txt} | {same_txt} | {one.text(1)} | {ratio(one)} | "
                                 f"{joint.text(1)} | {ratio(joint)} |")
        episodes = sorted({int(r.data.get("final_eval_episodes") or r.data.get("eval_episodes") or 0) for r in mine})
        offsets = sorted({int(r.data.get("eval_offset") or 0) for r in mine})
        lines += ["", f"BC: mean ± {int(confidence * 100)} % interval over seeds, {episodes} final episodes per cell "
                      f"from held-out seed offset {offsets}. The ratios are to the expert on the BC runs' own "
                      "episodes (the union of their seeds) where its quote keeps every episode's outcome, "
                      "else to the quote (`—` in that column).", ""]
    return "\n".join(lines) + "\n"
