"""The report (Table 1, figures, unfinished runs) on a hand-written sweep, the experiment configs and
their sweeps, the launcher configs, and (slow) every experiment end to end with tiny budgets."""

import csv
import io
import json
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from mope.config import CONF_DIR, compose
from mope.report import PAPER_TABLE1, main, make_report
from mope.report.stats import Stat

TASKS = ["intersection", "circular", "roundabout"]
METHODS = {"er": 0.0, "mope": 0.1}  # method -> offset of its success matrix
SEEDS = [0, 1, 2]
BASE = np.array([[0.6, 0.3, 0.1], [0.5, 0.7, 0.2], [0.4, 0.6, 0.5]])
SEED_SHIFT = {0: -0.05, 1: 0.0, 2: 0.1}
INITIAL = [0.0, 0.1, 0.05]


def success_matrix(method: str, seed: int) -> np.ndarray:
    return np.clip(BASE + METHODS[method] + SEED_SHIFT[seed] * np.array([1.0, 0.5, 2.0]), 0, 1)


def results(method: str, seed: int, R: np.ndarray, complete: bool = True, done: int | None = None,
            experiment: str = "scenario_adaptation", with_metrics: bool = True) -> dict:
    """A results.json of the loops' format (mope.results.Results)."""
    T = len(TASKS)
    done = T if done is None else done
    rows = [R[t].tolist() if t < done else [None] * T for t in range(T)]
    out = {"format": "mope-continual-v1", "complete": complete, "method": method, "policy": method,
           "seed": seed, "backend": "metadrive", "tasks": TASKS, "task_order": "paper", "experiment": experiment,
           "eval_scenarios": TASKS, "eval_episodes": 20,
           "matrices": {"success": rows, "crash": [[None] * T] * T},
           "initial": {"success": INITIAL}, "gates": {}, "task_stats": [], "identity": {}}
    if with_metrics:
        f = [R[j, j] - R[-1, j] for j in range(T - 1)]
        out["metrics"] = {"cl/final_success": float(R[-1].mean()), "cl/avg_success": float(R[-1].mean()),
                          "cl/forgetting": float(np.mean(f)), "cl/bwt": -float(np.mean(f)),
                          "cl/fwt": float(np.mean([R[i - 1, i] - INITIAL[i] for i in range(1, T)]))}
    if method == "mope":
        out["gates"] = {s: [{"after_task": t, "weights": list(np.full(t + 1, 1.0 / (t + 1))), "entropy": float(np.log(t + 1))}
                            for t in range(done)] for s in TASKS}
    return out


def write(path, data) -> None:
    path.mkdir(parents=True, exist_ok=True)
    (path / "results.json").write_text(json.dumps(data, indent=1))


@pytest.fixture
def sweep(tmp_path):
    """runs/continual/scenario_adaptation/...: er and mope (mope without stored metrics), 3 seeds, plus
    a pen seed, plus a half-finished mope seed."""
    root = tmp_path / "continual" / "scenario_adaptation"
    for method in METHODS:
        for seed in SEEDS:
            write(root / "metadrive" / "paper" / method / f"seed={seed}",
                  results(method, seed, success_matrix(method, seed), with_metrics=method == "er"))
    write(root / "metadrive" / "paper" / "pen" / "seed=0", results("pen", 0, success_matrix("er", 1)))
    write(root / "metadrive" / "paper" / "mope" / "seed=3",
          results("mope", 3, success_matrix("mope", 1), complete=False, done=1))
    (root / "metadrive" / "paper" / "ewc" / "seed=0" / "checkpoints").mkdir(parents=True)  # started, no task done
    return root


def t_interval(values):
    x = np.asarray(values, dtype=float)
    half = stats.t.ppf(0.975, df=len(x) - 1) * x.std(ddof=1) / np.sqrt(len(x))
    return x.mean(), half


def test_table_matches_a_hand_computation_and_lists_the_paper_numbers(sweep, tmp_path):
    rep = make_report(sweep, tmp_path / "out")
    rows = {r.method: r for r in rep.tables[("scenario_adaptation", "metadrive", "paper")]}
    assert list(rows) == ["er", "pen", "mope"]  # the paper's order, not the folders'
    md = (tmp_path / "out" / "table1.md").read_text()
    records = {r["method"]: r for r in csv.DictReader((tmp_path / "out" / "table1.csv").open())}
    for method in METHODS:
        assert rows[method].seeds == SEEDS
        for j, s in enumerate(TASKS):
            mean, half = t_interval([100 * success_matrix(method, k)[-1, j] for k in SEEDS])
            st = rows[method].success[s]
            assert st.n == 3 and st.mean == pytest.approx(mean) and st.half == pytest.approx(half)
            assert f"{mean:.2f} ± {half:.2f}" in md
            assert float(records[method][f"{s}_mean"]) == pytest.approx(mean, abs=1e-4)
            assert float(records[method][f"{s}_ci_high"]) == pytest.approx(mean + half, abs=1e-4)
            assert float(records[method][f"{s}_paper"]) == PAPER_TABLE1[method][s]
            assert f"{PAPER_TABLE1[method][s]:.2f}" in md
        # forgetting and FWT: stored for er, recomputed from the matrices for mope; the same numbers.
        Rs = [success_matrix(method, k) for k in SEEDS]
        mean, half = t_interval([100 * np.mean([R[j, j] - R[-1, j] for j in range(2)]) for R in Rs])
        assert rows[method].cl["cl/forgetting"].mean == pytest.approx(mean)
        assert rows[method].cl["cl/forgetting"].half == pytest.approx(half)
        assert rows[method].cl["cl/bwt"].mean == pytest.approx(-mean)
        fwt = [100 * np.mean([R[i - 1, i] - INITIAL[i] for i in range(1, 3)]) for R in Rs]
        assert rows[method].cl["cl/fwt"].mean == pytest.approx(np.mean(fwt))
    # One seed: the value and n=1, no interval; a method the paper lacks gets a dash.
    assert rows["pen"].success["roundabout"].n == 1
    pen_line = next(line for line in md.splitlines() if line.startswith("| pen |"))
    assert f"{100 * success_matrix('er', 1)[-1, 2]:.2f} (n=1)" in pen_line and "| — |" in pen_line


def test_unfinished_run_is_listed_and_figures_are_valid_pngs(sweep, tmp_path, capsys):
    assert main([str(sweep), "--out", str(tmp_path / "out")]) == 0
    printed = capsys.readouterr().out
    unfinished = sweep / "metadrive" / "paper" / "mope" / "seed=3" / "results.json"
    assert f"{unfinished}: mope, seed 3: 1/3 tasks done" in printed
    report_md = (tmp_path / "out" / "report.md").read_text()
    assert str(unfinished) in report_md and "1/3 tasks done" in report_md
    started = sweep / "metadrive" / "paper" / "ewc" / "seed=0"
    assert f"{started}: started, 0 tasks done" in printed and f"`{started}`: started" in report_md
    assert "Fig. 4 skipped" in printed
    name = "scenario_adaptation_metadrive_paper"
    for fname in [f"fig3_{name}.png", f"success_matrices_{name}.png", f"fig5_{name}.png", f"fig6_{name}.png"]:
        path = tmp_path / "out" / fname
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 5000, fname
        assert f"]({fname})" in report_md and str(path) in printed
    assert not list((tmp_path / "out").glob(".*tmp*"))  # no temporary file left behind


def test_every_mope_variant_gets_its_own_fig6_and_a_line_in_fig5(sweep, tmp_path):
    for seed in SEEDS:
        data = results("mope", seed, success_matrix("mope", seed))
        data["label"] = "mope_cascade"
        write(sweep / "metadrive" / "paper" / "mope_cascade" / f"seed={seed}", data)
    make_report(sweep, tmp_path / "out")
    report_md = (tmp_path / "out" / "report.md").read_text()
    name = "scenario_adaptation_metadrive_paper"
    for fname, caption in [(f"fig6_{name}.png", "Fig. 6: mope gate weights"),
                           (f"fig6_{name}_mope_cascade.png", "Fig. 6: mope_cascade gate weights")]:
        assert (tmp_path / "out" / fname).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"![{caption}]({fname})" in report_md
    assert "| mope_cascade | mope | 3 |" in report_md  # paired against the base MoPE row too


def test_the_cost_table_sums_each_jobs_cpu_seconds_and_leaves_out_runs_without_them(sweep, tmp_path):
    """er seeds carry the per-task CPU keys (seed k: training 60·(k+1) s and evaluation 120·(k+1) s per
    task); mope's runs predate them, and one er seed evaluated in worker processes."""
    for seed in SEEDS:
        data = results("er", seed, success_matrix("er", seed))
        data["task_stats"] = [{"task": s, "train_cpu_seconds": 60.0 * (seed + 1), "eval_cpu_seconds": 120.0 * (seed + 1),
                               "eval_env_steps": 2400.0 * (seed + 1)} for s in TASKS]
        data["task_stats"][0].update(initial_eval_cpu_seconds=30.0, initial_eval_env_steps=600.0)
        write(sweep / "metadrive" / "paper" / "er" / f"seed={seed}", data)
    workers = results("er", 4, success_matrix("er", 1))
    workers["task_stats"] = [{"task": s, "train_cpu_seconds": 1.0, "eval_cpu_seconds": 1.0} for s in TASKS]
    workers["identity"] = {"eval": ["intersection"], "continual": {"eval": {"num_workers": 2}}}  # the loops' layout
    write(sweep / "metadrive" / "paper" / "er" / "seed=4", workers)
    make_report(sweep, tmp_path / "out")
    records = {r["method"]: r for r in csv.DictReader((tmp_path / "out" / "cost.csv").open())}
    totals = [(3 * 60 * (k + 1) + 3 * 120 * (k + 1) + 30) / 60 for k in SEEDS]
    mean, half = t_interval(totals)
    er = records["er"]
    assert (int(er["jobs"]), int(er["jobs_without_cost"])) == (3, 1)
    assert float(er["total_core_min_mean"]) == pytest.approx(mean, abs=1e-4)
    assert float(er["total_core_min_ci_high"]) == pytest.approx(mean + half, abs=1e-4)
    assert float(er["train_core_min_mean"]) == pytest.approx(np.mean([3 * (k + 1) for k in SEEDS]), abs=1e-4)
    speeds = [(3 * 2400 * (k + 1) + 600) / (3 * 120 * (k + 1) + 30) for k in SEEDS]
    assert float(er["eval_steps_per_cpu_s_mean"]) == pytest.approx(np.mean(speeds), abs=1e-4)
    assert (int(records["mope"]["jobs"]), records["mope"]["total_core_min_mean"]) == (0, "")
    # A job whose weights came from another run (continual.trained_from) cost only its evaluation.
    data = results("er", 0, success_matrix("er", 0))
    data["task_stats"] = [{"task": s, "train_cpu_seconds": 600.0, "eval_cpu_seconds": 60.0, "eval_env_steps": 600.0,
                           "trained_from": "runs/continual/x/er/seed=0"} for s in TASKS]
    del data["task_stats"][1]["train_cpu_seconds"]  # a source from before the cost keys: still this job's cost
    data["label"] = "er_eval_only"
    write(sweep / "metadrive" / "paper" / "er_eval_only" / "seed=0", data)
    make_report(sweep, tmp_path / "again")
    again = {r["method"]: r for r in csv.DictReader((tmp_path / "again" / "cost.csv").open())}
    assert float(again["er_eval_only"]["train_core_min_mean"]) == 0.0
    assert float(again["er_eval_only"]["total_core_min_mean"]) == pytest.approx(3 * 60 / 60)
    report_md = (tmp_path / "out" / "report.md").read_text()
    assert "### What a job costs" in report_md
    assert f"5 seeds of the 1 method(s) with cost data: {5 * mean / 60:.1f} core-hours" in report_md
    # the labelled variant is listed in the table but left out of the sweep's sum
    assert (again["er_eval_only"]["variant"], again["er"]["variant"]) == ("True", "False")
    again_md = (tmp_path / "again" / "report.md").read_text()
    assert "| er_eval_only | 1 |" in again_md
    assert (f"5 seeds of the 1 method(s) with cost data (1 labelled variant(s) left out): {5 * mean / 60:.1f} "
            "core-hours") in again_md


def test_the_report_never_modifies_run_results_and_defaults_to_folder_report(sweep):
    before = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in sweep.rglob("results.json")}
    first = make_report(sweep)
    second = make_report(sweep)
    assert first.out == sweep / "report" and set(first.files) == set(second.files)
    runs_now = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in sweep.rglob("results.json")
                if not p.is_relative_to(sweep / "report")}
    assert runs_now == before
    assert all(f.parent == sweep / "report" or f.is_relative_to(sweep / "report" / "records") for f in second.files)
    # Its own output folder is not read as runs.
    assert len(second.collection.finished) == 7 and len(second.collection.unfinished) == 1


def test_broken_and_empty_folders_do_not_crash(tmp_path):
    write(tmp_path / "a", {"format": "something-else"})
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "results.json").write_text('{"format": "mope-cont')  # cut off mid-write
    rep = make_report(tmp_path)
    assert len(rep.collection.skipped) == 2 and not rep.tables
    assert (tmp_path / "report" / "table1.csv").is_file()
    with pytest.raises(FileNotFoundError, match="not a folder"):
        make_report(tmp_path / "nowhere")


def test_fig4_from_iterations(tmp_path):
    for seed in SEEDS:
        data = {"format": "mope-casegen-v1", "method": "mope", "seed": seed, "backend": "metadrive",
                "experiment": "case_generalization",
                "iterations": [{"iteration": k, "success": 0.5 + 0.1 * k + 0.01 * seed,
                                **({"label_error": {f"W_{j}": 0.1 * j + 0.01 * seed + 0.1 * (k - j)
                                                    for j in range(1, k + 1)}} if k else {})} for k in range(3)]}
        if seed != SEEDS[-1]:  # the last seed's record predates the labeler's evaluation
            data["labeler_eval"] = {"success": 0.9, "episodes": 50}
        write(tmp_path / f"seed={seed}", data)
    rep = make_report(tmp_path)
    fig = tmp_path / "report" / "fig4_case_generalization_metadrive.png"
    assert fig in rep.files and fig.stat().st_size > 5000
    assert not any("Fig. 4 skipped" in n for n in rep.notes)
    # Fig. 4's numbers beside it: mean ± half-width over the seeds per iteration, the labeler's own figure over the
    # runs that measured it, and the paper's MoPE (MetaDrive) at iterations 2 and 3.
    text = (tmp_path / "report" / "report.md").read_text()
    per_it = [Stat.of([100 * (0.5 + 0.1 * k + 0.01 * s) for s in SEEDS]) for k in range(3)]
    assert f"| mope | {', '.join(map(str, SEEDS))} | " + " | ".join(st.text(1) for st in per_it) + " |" in text
    assert f"| the labeler itself, same episodes | {len(SEEDS) - 1} runs | " + " | ".join(["90.0"] * 3) in text
    assert "| the paper's mope | | — | — | 84 |" in text
    # Forgetting across iterations: π_k on W_j, the mean over seeds (row π_2: W_1's 0.2 + mean seed term, W_2's 0.2 + …).
    m = np.mean([0.01 * s for s in SEEDS])
    assert "| policy | on W_1 | on W_2 | seeds |" in text
    assert f"| π_1 | {0.1 + m:.3f} | — | {len(SEEDS)} |" in text
    assert f"| π_2 | {0.2 + m:.3f} | {0.2 + m:.3f} | {len(SEEDS)} |" in text



def test_fig4_numbers_say_how_many_seeds_reached_each_iteration(tmp_path):
    """A run still going (seed 2 at iteration 0 only) is listed among its method's seeds; the later cells average the
    seeds that reached them and say so."""
    from mope.report.runs import Run
    from mope.report.tables import iterations_markdown

    success = {0: [0.1, 0.2, 0.3], 1: [0.3, 0.5, 0.4], 2: [0.2]}
    runs = [Run(tmp_path / f"seed={s}" / "results.json",
                {"method": "er", "seed": s, "iterations": [{"iteration": k, "success": v} for k, v in enumerate(vals)]})
            for s, vals in success.items()]
    text = iterations_markdown(runs)
    two = [Stat.of([100 * success[s][k] for s in (0, 1)]) for k in (1, 2)]
    assert (f"| er | 0, 1, 2 | {Stat.of([10.0, 30.0, 20.0]).text(1)} | {two[0].text(1)} (n=2) | "
            f"{two[1].text(1)} (n=2) |") in text


def test_the_iteration_cost_table_adds_each_iterations_probe_label_train_and_evaluation(tmp_path):
    """Case-generalization iterations carry improve_cpu_seconds and eval_cpu_seconds: iteration 0 costs its
    evaluation, later ones both; a run that stopped early counts where it got to and not in the total, and a run
    without the keys is left out."""
    def run(folder, method, seed, improve, evaluation):
        its = [{"iteration": 0, "success": 0.0, "eval_cpu_seconds": evaluation[0]}]
        its += [{"iteration": k, "success": 0.0, "improve_cpu_seconds": i, "eval_cpu_seconds": e}
                for k, (i, e) in enumerate(zip(improve, evaluation[1:]), start=1)]
        write(folder, {"format": "mope-casegen-v1", "method": method, "seed": seed, "backend": "metadrive",
                       "experiment": "case_generalization", "iterations": its})

    for k in range(3):  # seed k: iteration j's improve costs 600·j·(k+1) s, each evaluation 60·(k+1) s
        run(tmp_path / "mope" / f"seed={k}", "mope", k, [600.0 * j * (k + 1) for j in (1, 2, 3)], [60.0 * (k + 1)] * 4)
    run(tmp_path / "mope" / "seed=3", "mope", 3, [600.0], [60.0, 60.0])  # stopped after iteration 1
    write(tmp_path / "er" / "seed=0", {"format": "mope-casegen-v1", "method": "er", "seed": 0, "backend": "metadrive",
                                       "experiment": "case_generalization",
                                       "iterations": [{"iteration": 0, "success": 0.1}]})  # no cost keys
    make_report(tmp_path)
    text = (tmp_path / "report" / "report.md").read_text()
    assert "### What an iteration costs" in text
    it0 = t_interval([1.0 * (k + 1) for k in range(3)] + [1.0])
    it3 = t_interval([30.0 * (k + 1) + 1.0 * (k + 1) for k in range(3)])
    whole = [(600 * 6 + 4 * 60) * (k + 1) / 60 for k in range(3)]
    total = t_interval(whole)
    row = next(line for line in text.splitlines() if line.startswith("| mope | 4 |"))
    assert row.split(" | ")[2] == f"{it0[0]:.1f} ± {it0[1]:.1f}"
    assert f"{it3[0]:.1f} ± {it3[1]:.1f} (n=3)" in row and row.endswith(f"| {total[0]:.1f} ± {total[1]:.1f} |")
    assert "| er |" not in text.split("### What an iteration costs")[1].split("##")[0]
    assert f"3 seeds of each method with all iterations (variants left out): {3 * np.mean(whole) / 60:.1f} core-hours" in text
    # a labelled variant of mope is listed but not counted in the sweep
    for k in range(3):
        run(tmp_path / "mope_all" / f"seed={k}", "mope", k, [6000.0] * 3, [60.0] * 4)
        data = json.loads((tmp_path / "mope_all" / f"seed={k}" / "results.json").read_text())
        write(tmp_path / "mope_all" / f"seed={k}", {**data, "label": "mope_all"})
    make_report(tmp_path)
    text = (tmp_path / "report" / "report.md").read_text()
    assert "| mope_all | 3 |" in text
    assert f"(variants left out): {3 * np.mean(whole) / 60:.1f} core-hours" in text
    # cells that only one of the row's runs reached say (n=1) once
    for k in (1, 2, 3):
        run(tmp_path / "mope" / f"seed={k}", "mope", k, [], [60.0])  # iteration 0 only
    make_report(tmp_path)
    row = next(line for line in (tmp_path / "report" / "report.md").read_text().splitlines()
               if line.startswith("| mope | 4 |"))
    assert row.count("(n=1)") == 4 and "(n=1) (n=1)" not in row  # iterations 1-3 and the all-iterations cell


def test_variants_against_their_base_run_episode_by_episode(tmp_path):
    """A labelled variant (label er_all, method er) is set against the unlabelled er run of its seed at each iteration,
    paired by held-out episode seed: won / lost counts and the exact sign test. A variant without a base run of its
    seed gets no row, and the copied records keep the episodes_iter files the table reads."""
    def run(folder, label, seed, outcomes):
        data = {"format": "mope-casegen-v1", "method": "er", "seed": seed, "backend": "metadrive",
                "experiment": "case_generalization",
                "iterations": [{"iteration": k, "success": float(np.mean(o))} for k, o in enumerate(outcomes)]}
        if label:
            data["label"] = label
        write(folder, data)
        for k, o in enumerate(outcomes):
            (folder / f"episodes_iter_{k}.json").write_text(json.dumps(
                [{"seed": 100 + i, "success": bool(x)} for i, x in enumerate(o)]))

    n = 12
    base = [[0] * n, [1] * 3 + [0] * (n - 3)]
    variant = [[0] * n, [0] + [1] * 10 + [0]]  # iteration 1: lost episode 100, won episodes 103-110
    run(tmp_path / "er" / "seed=0", None, 0, base)
    run(tmp_path / "er_all" / "seed=0", "er_all", 0, variant)
    run(tmp_path / "er_all" / "seed=1", "er_all", 1, variant)  # no er seed 1: no row
    make_report(tmp_path)
    text = (tmp_path / "report" / "report.md").read_text()
    assert "### Variants against their base run, episode by episode" in text
    assert f"| er_all | er | 0 | 0 | 0 | 0 | {n} | 0 | 0 | 1 |" in text
    p = 2 * stats.binom.cdf(1, 9, 0.5)  # 8 won, 1 lost
    assert f"| er_all | er | 0 | 1 | {100 * 10 / n:.0f} | {100 * 3 / n:.0f} | {n} | 8 | 1 | {p:.2g} |" in text
    assert "| er_all | er | 1 |" not in text
    records = tmp_path / "report" / "records"
    assert len(list(records.rglob("episodes_iter_1.json"))) == 3


def test_fig7_from_the_renders_in_a_run_folder(tmp_path):
    """A case-generalization run folder with fig7/ renders gets a Fig. 7 panel (π_0 and π_N side by side, the
    outcomes at the failure step in the titles); a run whose renders are missing gets none, and says so."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mope.report.figures import render_outcome

    cases = [{"seed": s, "failure_step": 140 + s, "before": {"out_of_road": True}, "after": {}} for s in (1, 20)]
    base = {"format": "mope-casegen-v1", "method": "mope", "backend": "metadrive", "experiment": "case_generalization",
            "iterations": [{"iteration": k, "success": 0.2 * k} for k in range(4)], "renders": cases}
    write(tmp_path / "seed=0", {**base, "seed": 0})
    rng = np.random.default_rng(0)
    (tmp_path / "seed=0" / "fig7").mkdir()
    for case in cases:
        for when in ("before", "after"):
            plt.imsave(tmp_path / "seed=0" / "fig7" / f"seed={case['seed']}_{when}.png", rng.random((40, 40, 3)))
    rep = make_report(tmp_path)
    fig = tmp_path / "report" / "fig7_case_generalization_metadrive_mope_seed=0.png"
    assert fig in rep.files and fig.stat().st_size > 5000
    assert "fig7_case_generalization_metadrive_mope_seed=0.png" in (tmp_path / "report" / "report.md").read_text()
    assert render_outcome(cases[0]["before"], 141) == "out of road at step 141"
    assert render_outcome(cases[0]["after"], 141) == "still driving at step 141"

    (tmp_path / "seed=0" / "fig7" / "seed=20_after.png").unlink()  # one case incomplete: the other is drawn
    write(tmp_path / "seed=1", {**base, "seed": 1})  # renders listed, no PNGs
    rep = make_report(tmp_path)
    assert fig in rep.files
    assert not (tmp_path / "report" / "fig7_case_generalization_metadrive_mope_seed=1.png").exists()


# ------------------------------------------------------------------------------- the configs
def sweep_jobs(*args: str) -> list[list[str]]:
    """The jobs `python train.py -m <args>` launches, expanded as Hydra's basic sweeper does (nothing runs)."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    cfg = compose([a for a in args if a.startswith("+experiment=")])
    params = [f"{k}={v}" for k, v in (cfg.hydra.sweeper.params or {}).items()] + list(args)
    return BasicSweeper.split_arguments(OverridesParser.create().parse_overrides(params), None)[0]


ALL_METHODS = {"mope", "pen", "finetune", "joint", "er", "ewc", "owl"}


@pytest.mark.parametrize("experiment,methods,compose_every_job", [
    ("scenario_adaptation", ALL_METHODS, True),
    ("scenario_adaptation_quick", ALL_METHODS, False),  # the same sweep as above: first and last job only
    ("ablation", {"mope", "pen"}, True),
])
def test_experiment_sweeps_expand_to_methods_times_seeds(experiment, methods, compose_every_job):
    name = experiment
    cfg = compose([f"+experiment={experiment}"])
    assert cfg.stage == "continual" and cfg.experiment_name == name
    assert cfg.hydra.sweep.dir.startswith(f"runs/multirun/{name}/")
    jobs = sweep_jobs(f"+experiment={experiment}", "seed=0,1,2")
    assert len(jobs) == len(methods) * 3
    assert {o.split("=")[1] for job in jobs for o in job if o.startswith("method=")} == methods
    if not compose_every_job:
        jobs = [jobs[0], jobs[-1]]
    cfgs = [compose(job) for job in jobs]
    assert {c.method.name for c in cfgs} == (methods if compose_every_job else {"mope", "owl"})
    assert len({c.continual.out_dir for c in cfgs}) == len(jobs)
    assert all(c.continual.out_dir.startswith(f"runs/continual/{name}/metadrive/paper/") for c in cfgs)
    # Each method brings its own policy network.
    assert all(c.policy.name == {"mope": "mope", "pen": "pen", "owl": "owl"}.get(c.method.name, "mlp") for c in cfgs)


def test_experiment_budgets_and_task_order_sweep():
    full = compose(["+experiment=scenario_adaptation"])
    assert full.continual.steps_per_task == 20000 and full.continual.lr_schedule == "cosine"  # session 10
    assert full.continual.eval.episodes == 20
    assert full.continual.eval.final_episodes == 50  # Table 1's row (issue #13)
    # `-m` alone runs five seeds of every method
    jobs = sweep_jobs("+experiment=scenario_adaptation")
    assert len(jobs) == 7 * 5 and {o for job in jobs for o in job if o.startswith("seed=")} == {
        f"seed={s}" for s in range(5)}
    assert full.dataset.transitions == 50000 and list(full.tasks.order) == TASKS
    quick = compose(["+experiment=scenario_adaptation_quick"])
    assert quick.continual.steps_per_task < full.continual.steps_per_task
    assert quick.continual.eval.episodes < full.continual.eval.episodes
    # the quick grid reuses the full grid's datasets (same dataset settings, so the same keys)
    assert quick.dataset == full.dataset and quick.continual.eval.num_workers == full.continual.eval.num_workers == 0
    assert len(sweep_jobs("+experiment=scenario_adaptation", "seed=0,1,2", "tasks=paper,reverse")) == 42
    # A method list on the command line replaces the experiment's.
    assert len(sweep_jobs("+experiment=scenario_adaptation", "seed=0", "method=mope,pen")) == 2


def test_launcher_configs_compose():
    from hydra.utils import get_class

    joblib = compose(["+experiment=scenario_adaptation", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2"])
    assert joblib.hydra.launcher.n_jobs == 2
    get_class(joblib.hydra.launcher._target_)
    slurm = compose(["+experiment=scenario_adaptation", "hydra/launcher=slurm", "hydra.launcher.partition=gpu"])
    launcher = slurm.hydra.launcher
    assert launcher._target_.endswith("SlurmLauncher") and launcher.partition == "gpu"
    assert launcher.timeout_min > 0 and launcher.cpus_per_task == 1 + compose().continual.eval.num_workers
    assert launcher.max_num_timeout > 0
    get_class(launcher._target_)


# ------------------------------------------------------------------------------ end to end (slow)
@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    """One dataset root for every smoke run (same experts, sizes and seed: collected once)."""
    return tmp_path_factory.mktemp("data")


#: Every experiment config, and the smoke runs below that cover them.
EXPERIMENTS = sorted(p.stem for p in (CONF_DIR / "experiment").glob("*.yaml"))
STREAM_SMOKE = [("scenario_adaptation", "er", "false"), ("scenario_adaptation_quick", "owl", "false"),
                ("ablation", "mope", "true"), ("imitation_ceiling", "joint", "false")]
CASE_SMOKE = ["case_generalization", "case_generalization_quick"]


def test_every_experiment_config_composes_and_has_a_smoke_run():
    assert sorted([e for e, _, _ in STREAM_SMOKE] + CASE_SMOKE) == EXPERIMENTS
    for name in EXPERIMENTS:
        cfg = compose([f"+experiment={name}"])
        assert cfg.experiment_name == name and cfg.stage in ("continual", "case_generalization")


@pytest.mark.slow
@pytest.mark.parametrize("experiment,method,initial", STREAM_SMOKE)
def test_smoke_every_experiment_end_to_end_then_report(tmp_path, random_experts, datasets, experiment, method, initial):
    """Smoke run: one method of each experiment through the stream with tiny budgets, then the report."""
    from mope.run import run

    runs = tmp_path / "runs"
    cfg = compose([
        f"+experiment={experiment}", f"method={method}", "~logger", f"+run_dir={tmp_path / 'hydra'}",
        f"continual.out_dir='{runs}/continual/${{experiment_name}}/${{env.backend}}/${{tasks.name}}/${{method.name}}/seed=${{seed}}'",
        f"dataset.root={datasets}", f"continual.eval.initial={initial}", f"dataset.expert={random_experts}/${{scenario}}/policy.pt",
        "dataset.transitions=150", "dataset.only_success=false", "continual.steps_per_task=30",
        "continual.batch_size=64", "continual.eval.episodes=2", "continual.eval.final_episodes=2",
        "continual.eval.num_workers=0",
        "continual.progress=false", "policy.hidden_sizes=[32,32]", "replay.history_size=100"])
    assert cfg.continual.out_dir == f"{runs}/continual/{experiment}/metadrive/paper/{method}/seed=0"
    res = run(cfg)
    assert res["complete"] and res["method"] == method and res["experiment"] == experiment
    rep = make_report(runs)
    rows = rep.tables[(experiment, "metadrive", "paper")]
    assert [r.method for r in rows] == [method] and rows[0].success["roundabout"].n == 1
    assert not rep.collection.unfinished and (runs / "report" / "report.md").is_file()
    assert np.isfinite(rows[0].cl["cl/fwt"].mean) == (initial == "true")


@pytest.mark.slow
@pytest.mark.parametrize("experiment", CASE_SMOKE)
def test_smoke_case_generalization_with_the_routed_labeler_then_report(tmp_path, random_experts, datasets, experiment):
    """Both case-generalization experiments on MetaDrive with tiny budgets, the labeler routing every
    state to (random stand-in) experts by segment; then Fig. 4 from the report."""
    import torch

    from mope.case_generalization import load_aggregated
    from mope.experts.labelers import RoutedLabeler
    from mope.envs.scenarios import KINDS
    from mope.run import run

    kinds = ("intersection", "circular", "roundabout")
    paths = {k: random_experts / k / "policy.pt" for k in kinds}
    runs = tmp_path / "runs"
    cfg = compose([
        f"+experiment={experiment}", "method=mope", "~logger", f"+run_dir={tmp_path / 'hydra'}",
        f"continual.out_dir='{runs}/continual/${{experiment_name}}/${{env.backend}}/${{tasks.name}}/${{method.name}}/seed=${{seed}}'",
        f"dataset.root={datasets}", f"dataset.expert={random_experts}/${{scenario}}/policy.pt",
        "dataset.transitions=150", "dataset.only_success=false", "tasks.order=[intersection]",
        "continual.steps_per_task=20", "continual.batch_size=32", "continual.eval.episodes=1",
        "continual.eval.num_workers=0", "continual.eval.initial=false", "continual.progress=false",
        "policy.hidden_sizes=[32,32]", "replay.history_size=100",
        "case_generalization.labeler={" + ",".join(f"{k}:'{v}'" for k, v in paths.items()) + "}",
        "case_generalization.iterations=1", "case_generalization.eval_episodes=2",
        "case_generalization.probe_episodes=2", "case_generalization.num_workers=0",
        "case_generalization.renders=0", "scenarios.urban.horizon=60"])
    res = run(cfg)
    assert res["complete"] and res["experiment"] == experiment and len(res["iterations"]) == 2
    it = res["iterations"][1]
    assert it["trained"] and it["dataset_size"] > 0
    w = load_aggregated(f"{runs}/continual/{experiment}/metadrive/paper/mope/seed=0/datasets/W_1.pt")
    segs = [KINDS[c] for c in w["segment"].tolist()]
    assert set(segs) <= set(kinds)
    assert torch.equal(w["action"], RoutedLabeler(paths).label(w["observation"], segs)["action"])
    make_report(runs)
    assert (runs / "report" / f"fig4_{experiment}_metadrive.png").is_file()


def test_gates_csv_routing_accuracy_and_no_forgetting_table(tmp_path):
    """gates.csv holds one row per method, phase, scenario and expert; routing accuracy and the
    own-expert share come from the argmax shares; report.md has R[j, j] against R[T−1, j]."""
    root = tmp_path / "sa"
    # after task t, scenario j's argmax share: seed 0 routes every task's states to its own expert,
    # seed 1 sends intersection's states to the newest expert (routing counts it right, own does not)
    for seed in (0, 1):
        data = results("mope", seed, success_matrix("mope", seed))
        gates = {}
        for j, s in enumerate(TASKS):
            entries = []
            for t in range(3):
                share = np.zeros(t + 1)
                share[min(j, t) if (seed == 0 or j > 0) else t] = 1.0
                entries.append({"after_task": t, "weights": share.tolist(), "entropy": 0.0, "argmax_share": share.tolist()})
            gates[s] = entries
        data["gates"] = gates
        write(root / "metadrive" / "paper" / "mope" / f"seed={seed}", data)
        write(root / "metadrive" / "paper" / "pen" / f"seed={seed}", results("pen", seed, success_matrix("er", seed)))
    make_report(root, tmp_path / "out")
    rows = list(csv.DictReader((tmp_path / "out" / "gates.csv").open()))
    assert {"phase", "scenario", "expert", "weight", "entropy", "routing_accuracy"} <= set(rows[0])
    assert len(rows) == 3 * (1 + 2 + 3)  # scenarios × experts per phase (phases 0, 1, 2)
    last = {(r["scenario"], int(r["expert"])): r for r in rows if r["phase"] == "2"}
    assert float(last[("intersection", 0)]["weight"]) == pytest.approx(0.5)  # seed 0: 1.0, seed 1: 0.0
    assert float(last[("intersection", 2)]["routing_accuracy"]) == pytest.approx(1.0)
    assert float(last[("intersection", 2)]["own_expert_share"]) == pytest.approx(0.5)
    assert float(last[("roundabout", 2)]["own_expert_share"]) == pytest.approx(1.0)
    md = (tmp_path / "out" / "report.md").read_text()
    assert "Routing after the last task" in md and "R[j, j] against R[T−1, j]" in md
    R0, R1 = success_matrix("mope", 0), success_matrix("mope", 1)
    diff = np.mean([R0[-1, 0] - R0[0, 0], R1[-1, 0] - R1[0, 0]]) * 100
    assert f"| mope | intersection | " in md and f"{diff:.1f}" in md


def test_imitation_ceiling_table_sets_bc_beside_the_shipped_expert(tmp_path):
    root = tmp_path / "ic"
    experts = tmp_path / "experts"
    (experts / "metadrive" / "circular").mkdir(parents=True)
    (experts / "metadrive" / "circular" / "eval.json").write_text(json.dumps(
        {"success": 0.8, "episodes": 100, "eval_seeds": [100100, 100200]}))
    for seed, (one, joint) in enumerate([(0.7, 0.5), (0.9, 0.7)]):
        single = results("joint", seed, np.full((3, 3), one), experiment="imitation_ceiling")
        single.update(tasks=["circular"], eval_scenarios=["circular"], task_order="only_circular",
                      matrices={"success": [[one]]}, initial=None, final_eval_episodes=100, eval_offset=100)
        write(root / "metadrive" / "only_circular" / "joint" / f"seed={seed}", single)
        R = np.full((3, 3), 0.1)
        R[-1, 1] = joint
        write(root / "metadrive" / "paper" / "joint" / f"seed={seed}",
              results("joint", seed, R, experiment="imitation_ceiling") | {"final_eval_episodes": 100, "eval_offset": 100})
    # a lever's variant (another label) gets its own row, not pooled with the default's
    lever = results("joint", 0, np.full((3, 3), 0.1), experiment="imitation_ceiling") | {
        "label": "joint_20k", "final_eval_episodes": 100, "eval_offset": 100}
    lever["matrices"]["success"][-1][1] = 0.8
    write(root / "metadrive" / "paper" / "joint_20k" / "seed=0", lever)
    from mope.report import ceiling_markdown, find_runs

    text = ceiling_markdown(find_runs(root).finished, experts_root=experts)
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in text.splitlines() if line.startswith("| circular")]
    cells = next(r for r in rows if r[1] == "joint")
    assert cells[2].startswith("80.0 (100, 100100–100199)")
    assert cells[3] == "—"  # the quote keeps no per-episode outcomes: the ratios are to the quote
    assert cells[4].startswith("80.0 ±") and cells[5] == "1.00"  # one-task BC: mean of 70 and 90
    assert cells[6].startswith("60.0 ±") and cells[7] == "0.75"  # joint BC: mean of 50 and 70
    lever_row = next(r for r in rows if r[1] == "joint_20k")
    assert lever_row[4] == "—" and lever_row[6].startswith("80.0") and lever_row[7] == "1.00"
    assert "[100] final episodes" in text and "offset [100]" in text
    make_report(root, tmp_path / "out")
    assert (tmp_path / "out" / "imitation_ceiling.md").is_file()

    # a run that records its own expert (results.json's `experts`, since session 8) is set against
    # that expert, in a row of its own, not against the shipped eval.json
    newer = dict(single, matrices={"success": [[0.95]]}, seed=5,
                 experts={"circular": {"key": "k", "expert_sha256": "f" * 64, "success": 1.0, "episodes": 200,
                                       "eval_seeds": [100100, 100300]}})
    write(root / "metadrive" / "only_circular" / "joint_new" / "seed=5", newer)
    text = ceiling_markdown(find_runs(root).finished, experts_root=experts)
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in text.splitlines() if line.startswith("| circular")]
    new_row = next(r for r in rows if r[1] == "joint · expert ffffffff")
    assert new_row[2].startswith("100.0 (200, 100100–100299)") and new_row[4].startswith("95.0") and new_row[5] == "0.95"
    old_row = next(r for r in rows if r[1].startswith("joint · expert") and r[1] != "joint · expert ffffffff")
    assert old_row[2].startswith("80.0") and old_row[4].startswith("80.0 ±")


def test_imitation_ceiling_under_another_protocol_is_set_against_that_protocols_expert_quote(tmp_path):
    """Runs under protocol=paper get their own section, beside the expert's eval-paper.json; a record
    that kept the held-out quote (as the paper-protocol runs before session 10 did) is not used."""
    from mope.report import ceiling_markdown, find_runs

    root, experts = tmp_path / "ic", tmp_path / "experts"
    (experts / "metadrive" / "circular").mkdir(parents=True)
    sha = "a" * 64
    (experts / "metadrive" / "circular" / "eval.json").write_text(json.dumps(
        {"policy_sha256": sha, "success": 0.5, "episodes": 100, "eval_seeds": [100100, 100200]}))
    (experts / "metadrive" / "circular" / "eval-paper.json").write_text(json.dumps(
        {"policy_sha256": sha, "success": 1.0, "episodes": 100, "eval_seeds": [100100, 100200], "protocol": "paper"}))
    held_quote = {"key": "k", "expert_sha256": sha, "success": 0.5, "episodes": 100, "eval_seeds": [100100, 100200]}
    for protocol, success in (("heldout", 0.4), ("paper", 0.9)):
        run = results("joint", 0, np.full((3, 3), success), experiment="imitation_ceiling")
        run.update(tasks=["circular"], eval_scenarios=["circular"], task_order="only_circular", protocol=protocol,
                   matrices={"success": [[success]]}, initial=None, final_eval_episodes=100, eval_offset=100,
                   experts={"circular": held_quote})
        write(root / f"metadrive{'' if protocol == 'heldout' else '-paper'}" / "only_circular" / "joint" / "seed=0", run)
    text = ceiling_markdown(find_runs(root).finished, experts_root=experts)
    held, paper = text.split("**metadrive, paper protocol**")
    assert held.startswith("**metadrive**")
    row = lambda part: next([c.strip() for c in line.strip("|").split("|")]  # noqa: E731
                            for line in part.splitlines() if line.startswith("| circular"))
    assert row(held)[2].startswith("50.0 (100") and row(held)[4].startswith("40.0") and row(held)[5] == "0.80"
    assert row(paper)[2].startswith("100.0 (100") and row(paper)[4].startswith("90.0") and row(paper)[5] == "0.90"
    make_report(root, tmp_path / "out")
    assert "paper protocol" in (tmp_path / "out" / "imitation_ceiling.md").read_text()


def test_imitation_ceiling_ratio_is_to_the_expert_on_the_bc_runs_own_episodes(tmp_path):
    """An expert quote that keeps every episode's outcome (``episodes_detail``, since session 11) is
    cut to the seeds the BC runs played: 200 quoted episodes at 0.25, of which the BC runs' 100 hold
    all 50 successes, give the expert 50 % on those episodes, and the ratio is to that."""
    from mope.report import ceiling_markdown, find_runs

    root, experts = tmp_path / "ic", tmp_path / "experts"
    (experts / "metadrive" / "circular").mkdir(parents=True)
    sha = "b" * 64
    detail = [{"seed": 100100 + i, "success": i < 50} for i in range(200)]
    (experts / "metadrive" / "circular" / "eval.json").write_text(json.dumps(
        {"policy_sha256": sha, "success": 0.25, "episodes": 200, "eval_seeds": [100100, 100300],
         "episodes_detail": detail}))
    quote = {"key": "k", "expert_sha256": sha, "success": 0.25, "episodes": 200, "eval_seeds": [100100, 100300]}
    for seed, success in enumerate((0.4, 0.5)):
        run = results("joint", seed, np.full((3, 3), success), experiment="imitation_ceiling")
        run.update(tasks=["circular"], eval_scenarios=["circular"], task_order="only_circular",
                   matrices={"success": [[success]]}, initial=None, final_eval_episodes=100, experts={"circular": quote})
        folder = root / "metadrive" / "only_circular" / "joint" / f"seed={seed}"
        write(folder, run)
        played = [{"seed": 100100 + i, "success": i < 100 * success} for i in range(100)]
        (folder / "episodes_task_0.json").write_text(json.dumps({"circular": played}))
    text = ceiling_markdown(find_runs(root).finished, experts_root=experts)
    cells = next([c.strip() for c in line.strip("|").split("|")] for line in text.splitlines() if line.startswith("| circular"))
    assert cells[2].startswith("25.0 (200, 100100–100299)")
    assert cells[3] == "50.0 (100)"
    assert cells[4].startswith("45.0 ±") and cells[5] == "0.90"  # 45 / 50, not 45 / 25

    # a run whose episodes are not all in the quote falls back to the quote
    for i, folder in enumerate(sorted((root / "metadrive" / "only_circular" / "joint").iterdir())):
        (folder / "episodes_task_0.json").write_text(json.dumps({"circular": [{"seed": 200000 + i, "success": True}]}))
    text = ceiling_markdown(find_runs(root).finished, experts_root=experts)
    cells = next([c.strip() for c in line.strip("|").split("|")] for line in text.splitlines() if line.startswith("| circular"))
    assert cells[3] == "—" and cells[5] == "1.80"


def test_paired_differences_pair_by_seed_and_say_which_are_resolved(sweep, tmp_path):
    from mope.report import paired_markdown
    from mope.report.runs import Run

    make_report(sweep, tmp_path / "out")
    md = (tmp_path / "out" / "table1.md").read_text()
    # mope = er + 0.1 on every cell (before clipping at 1): the hand-computed per-seed differences
    diffs = [100 * (success_matrix("mope", k)[-1].mean() - success_matrix("er", k)[-1].mean()) for k in SEEDS]
    mean, half = t_interval(diffs)
    assert f"| mope | er | 3 | {mean:.1f} ± {half:.1f} |" in md and "| mope better |" in md
    # pen finished seed 0 only: one paired seed, no interval, no verdict
    assert "| mope | pen | 1 |" in md and "| one seed |" in md
    # a difference whose sign changes with the seed is not resolved; seeds pair by seed, not by order
    shift = {0: 0.1, 1: -0.1, 2: 0.05}
    ref = [Run(tmp_path / f"a{k}", results("mope", k, np.clip(BASE + shift[k], 0, 1))) for k in SEEDS]
    other = [Run(tmp_path / f"b{k}", results("er", k, BASE)) for k in reversed(SEEDS)]
    text = paired_markdown({"mope_variant": ref, "er": other}, TASKS)
    mean, half = t_interval([100 * (np.clip(BASE + shift[k], 0, 1)[-1].mean() - BASE[-1].mean()) for k in SEEDS])
    assert f"| mope_variant | er | 3 | {mean:.1f} ± {half:.1f} |" in text and "no (interval holds 0)" in text
    assert paired_markdown({"er": other}, TASKS) == ""  # no MoPE row, no table
    # seeds needed: the fewest n whose t interval of this mean and SD excludes 0, by hand
    from mope.report.stats import seeds_needed
    d = np.array([100 * (np.clip(BASE + shift[k], 0, 1)[-1].mean() - BASE[-1].mean()) for k in SEEDS])
    need = next(m for m in range(2, 10_000) if stats.t.ppf(0.975, m - 1) * d.std(ddof=1) / np.sqrt(m) < abs(d.mean()))
    assert seeds_needed(d.mean(), d.std(ddof=1)) == need and text.splitlines()[2].endswith(f"| {need} |")
    assert seeds_needed(0.0, 1.0) is None and seeds_needed(5.0, 0.0) == 2


def episode_run(folder: Path, method: str, seed: int, wins: dict, shuffle: bool = False):
    """A finished run whose final episodes are ``wins`` ({scenario: [bool, ...]}, episode seeds 100000+),
    its last success row their means; ``shuffle`` writes the episodes in another order."""
    from mope.report.runs import Run

    R = np.tile(np.array([[np.mean(wins[s]) for s in TASKS]]), (3, 1))
    write(folder, results(method, seed, R))
    eps = {s: [{"seed": 100000 + i, "success": bool(w)} for i, w in enumerate(wins[s])] for s in TASKS}
    if shuffle:
        eps = {s: rows[::-1] for s, rows in eps.items()}
    (folder / "episodes_task_2.json").write_text(json.dumps(eps))
    return Run(folder / "results.json", json.loads((folder / "results.json").read_text()))


def test_episode_pairs_split_the_spread_into_episode_noise_and_seeds(tmp_path):
    from mope.report import paired_episodes

    rng = np.random.default_rng(3)
    n = 200
    # One seed, independent coin flips: the bootstrap's spread is the episode noise, and both equal
    # the hand-computed standard error of the average paired difference.
    a = {s: rng.random(n) < 0.7 for s in TASKS}
    b = {s: rng.random(n) < 0.5 for s in TASKS}
    ref = [episode_run(tmp_path / "a0", "mope", 0, a)]
    oth = [episode_run(tmp_path / "b0", "pen", 0, b, shuffle=True)]  # pairs by episode seed, not by order
    p = paired_episodes(ref, oth, TASKS, n_resamples=20_000)
    d = {s: a[s].astype(float) - b[s].astype(float) for s in TASKS}
    assert p.seeds == [0] and p.episodes == 3 * n
    assert p.mean == pytest.approx(100 * np.mean([d[s].mean() for s in TASKS]))
    se = 100 * np.sqrt(sum(d[s].var(ddof=1) / n for s in TASKS)) / 3
    assert p.episode_se == pytest.approx(se)
    assert (p.high - p.low) / (2 * 1.96) == pytest.approx(se, rel=0.08)
    assert p.seeds_needed is None and np.isnan(p.seed_sd)

    # Four seeds without episode noise: on its first m scenarios mope wins every episode and pen loses
    # it, on the others both succeed, so every episode of a scenario gives the same difference. The
    # whole spread is then the seeds' and the bootstrap is the plain bootstrap of the per-seed values.
    first = {0: 1, 1: 3, 2: 0, 3: 2}
    ref, oth = [], []
    for k, m in first.items():
        ref.append(episode_run(tmp_path / f"c{k}", "mope", k, {s: np.ones(n, bool) for s in TASKS}))
        oth.append(episode_run(tmp_path / f"d{k}", "pen", k, {s: np.full(n, j >= m) for j, s in enumerate(TASKS)}))
    p = paired_episodes(ref, oth, TASKS, n_resamples=20_000)
    per_seed = 100 * np.array(list(first.values())) / 3
    assert p.mean == pytest.approx(per_seed.mean())
    assert p.episode_se == 0.0 and p.seed_sd == pytest.approx(per_seed.std(ddof=1))
    assert (p.high - p.low) / (2 * 1.96) == pytest.approx(per_seed.std(ddof=0) / 2, rel=0.1)
    # Student t with this mean and spread: the smallest n whose interval excludes 0, by hand.
    sd = per_seed.std(ddof=1)
    need = next(m for m in range(2, 100) if stats.t.ppf(0.975, m - 1) * sd / np.sqrt(m) < per_seed.mean())
    assert p.seeds_needed == need
    # A seed without its final episodes (a transcribed record) is left out; none left: None.
    (tmp_path / "d3" / "episodes_task_2.json").unlink()
    assert paired_episodes(ref, oth, TASKS).seeds == [0, 1, 2]
    assert paired_episodes(ref[3:], oth[3:], TASKS) is None


def test_case_generalization_runs_pair_on_their_last_iterations_episodes(tmp_path):
    """A case-generalization run's final policy is its last iteration's (iteration T plays after task T − 1):
    MoPE and ER pair episode by episode on episodes_iter_3.json, not on an earlier iteration's file; a run
    that has not reached iteration T has no final episodes."""
    from mope.report import paired_episodes
    from mope.report.runs import Run

    def run(folder, method, seed, per_iteration):
        data = {"format": "mope-casegen-v1", "method": method, "seed": seed, "backend": "metadrive",
                "experiment": "case_generalization", "tasks": ["urban_1", "urban_2", "urban_3"],
                "eval_scenarios": ["urban"],
                "iterations": [{"iteration": k, "success": float(np.mean(o))} for k, o in enumerate(per_iteration)]}
        write(folder, data)
        for k, o in enumerate(per_iteration):
            (folder / f"episodes_iter_{k}.json").write_text(json.dumps(
                [{"seed": 100000 + i, "success": bool(x)} for i, x in enumerate(o)]))
        return Run(folder / "results.json", data)

    n = 20
    zeros = [0] * n
    ref, oth = [], []
    for k, wins in enumerate((6, 2, 4)):  # MoPE wins the first `wins` episodes at iteration 3, ER none
        ref.append(run(tmp_path / f"m{k}", "mope", k, [zeros, zeros, [1] * n, [1] * wins + [0] * (n - wins)]))
        oth.append(run(tmp_path / f"e{k}", "er", k, [zeros, zeros, zeros, zeros]))
    assert ref[0].final_episodes() == {"urban": {100000 + i: i < 6 for i in range(n)}}
    p = paired_episodes(ref, oth, ["urban"], n_resamples=2_000)
    assert p.seeds == [0, 1, 2] and p.episodes == n
    assert p.mean == pytest.approx(100 * np.mean([6, 2, 4]) / n)  # iteration 2's 100 % would give 100
    short = run(tmp_path / "m3", "mope", 3, [zeros, zeros, zeros])  # stopped after iteration 2
    assert short.final_episodes() is None


def test_the_report_writes_the_episode_pairs_and_paired_csv(tmp_path):
    root = tmp_path / "runs"
    rng = np.random.default_rng(0)
    for k in SEEDS:
        episode_run(root / "mope" / f"seed={k}", "mope", k, {s: rng.random(50) < 0.9 for s in TASKS})
        episode_run(root / "pen" / f"seed={k}", "pen", k, {s: rng.random(50) < 0.6 for s in TASKS})
    write(root / "er" / "seed=0", results("er", 0, BASE))  # no episode records: t-pairs only
    make_report(root, tmp_path / "out")
    md = (tmp_path / "out" / "report.md").read_text()
    assert "on the same episodes: seeds × episodes" in md
    line = next(x for x in md.splitlines() if x.startswith("| mope | pen | 3 | 150 |"))
    assert line.split("|")[7].strip() == "yes"  # 0.9 against 0.6 on 150 episodes a seed
    section = md.split("on the same episodes: seeds × episodes")[1].split("###")[0]
    assert "| mope | pen |" in section and "| mope | er |" not in section  # er has no episodes: left out
    rows = {r["other"]: r for r in csv.DictReader((tmp_path / "out" / "paired.csv").open())}
    assert rows["pen"]["episode_seeds"] == "3" and rows["pen"]["paired_seeds"] == "3"
    assert rows["pen"]["seeds_needed"] != "" and "episode_seeds_needed" in rows["pen"]
    assert float(rows["pen"]["bootstrap_ci_low"]) > 0
    assert rows["er"]["paired_seeds"] == "1" and rows["er"]["episode_seeds"] == "0" and rows["er"]["bootstrap_ci_low"] == ""


def test_each_protocol_gets_its_own_table(tmp_path):
    root = tmp_path / "runs"
    for seed in SEEDS:
        write(root / "heldout" / f"seed={seed}", results("mope", seed, success_matrix("mope", seed)))
        write(root / "paper" / f"seed={seed}", {**results("mope", seed, success_matrix("er", seed)), "protocol": "paper"})
    rep = make_report(root, tmp_path / "out")
    assert set(rep.tables) == {("scenario_adaptation", "metadrive", "paper"),
                               ("scenario_adaptation [paper protocol]", "metadrive", "paper")}
    md = (tmp_path / "out" / "table1.md").read_text()
    assert "scenario_adaptation [paper protocol]" in md


def test_forgetting_is_also_compared_on_the_same_episodes(tmp_path):
    from mope.report import forgetting_markdown
    from mope.report.runs import Run

    R = np.array([[1.0, 0.0, 0.0], [0.9, 0.8, 0.0], [0.6, 0.8, 0.5]])  # last row over more episodes
    folder = tmp_path / "mope" / "seed=0"
    write(folder, results("mope", 0, R))
    eps = lambda wins: [{"seed": 100000 + i, "success": w} for i, w in enumerate(wins)]  # noqa: E731
    (folder / "episodes_task_0.json").write_text(json.dumps({"intersection": eps([True] * 4)}))
    (folder / "episodes_task_1.json").write_text(json.dumps({"circular": eps([True, True, False, True])}))
    (folder / "episodes_task_2.json").write_text(json.dumps({"intersection": eps([True, False, True, True] + [False] * 6),
                                                             "circular": eps([True, True, False, True] + [False] * 6)}))
    text = forgetting_markdown({"mope": [Run(folder / "results.json", json.loads((folder / "results.json").read_text()))]},
                               TASKS, TASKS)
    # intersection: 3 of the 4 first episodes still succeed (-25 points), one outcome changed
    assert "| mope | intersection | 100.0 (n=1) | 60.0 (n=1) | -40.0 (n=1) | -25.0 (n=1) | 1 of 4 |" in text
    assert "| mope | circular | 80.0 (n=1) | 80.0 (n=1) | 0.0 (n=1) | 0.0 (n=1) | 0 of 4 |" in text
    # The report's records/ keep the episode files, so the same table comes from the archive alone.
    make_report(tmp_path / "mope", tmp_path / "out")
    archived = tmp_path / "out" / "records" / "scenario_adaptation" / "metadrive" / "paper" / "mope" / "seed=0"
    assert sorted(p.name for p in archived.iterdir()) == ["episodes_task_0.json", "episodes_task_1.json",
                                                           "episodes_task_2.json", "results.json"]
    again = forgetting_markdown({"mope": [Run(archived / "results.json", json.loads((archived / "results.json").read_text()))]},
                                TASKS, TASKS)
    assert again == text


def test_a_case_generalization_runs_experts_continue_the_streams():
    """Fig. 6's legend: MoPE's experts after case generalization are the stream's, then one per iteration."""
    from mope.report.runs import Run

    case = Run(Path("r/results.json"), {"tasks": ["urban_1", "urban_2"], "stream": {"tasks": list(TASKS)}})
    assert case.expert_tasks == [*TASKS, "urban_1", "urban_2"]
    assert Run(Path("s/results.json"), {"tasks": list(TASKS)}).expert_tasks == list(TASKS)


def test_a_complete_run_that_evaluated_only_the_last_task_counts_as_finished(tmp_path):
    """A test-time row (``continual.trained_from`` with ``continual.eval.episodes=0``) has no rows
    before the last; complete, it is a Table 1 row. Without its last row, or unmarked, it is not."""
    from mope.report.runs import find_runs

    R = success_matrix("er", 0)
    root = tmp_path / "continual" / "scenario_adaptation" / "metadrive" / "paper"
    last_only = results("owl_long", 0, R)
    last_only["matrices"]["success"][:-1] = [[None] * len(TASKS)] * (len(TASKS) - 1)
    write(root / "owl_long" / "seed=0", last_only)
    write(root / "owl_long" / "seed=1", {**last_only, "seed": 1, "complete": False})
    no_last = results("owl_long", 2, R)
    no_last["matrices"]["success"][-1] = [None] * len(TASKS)
    write(root / "owl_long" / "seed=2", no_last)
    found = find_runs(tmp_path / "continual")
    assert [r.seed for r in found.finished] == [0]
    assert sorted(r.seed for r in found.unfinished) == [1, 2]
    rep = make_report(tmp_path / "continual", tmp_path / "out")
    row = {r.method: r for r in rep.tables[("scenario_adaptation", "metadrive", "paper")]}["owl_long"]
    assert row.success["roundabout"].mean == pytest.approx(100 * R[-1, 2])


def test_the_report_archives_every_record_and_a_report_from_the_archive_is_the_same(sweep, tmp_path):
    first = make_report(sweep, tmp_path / "out")
    records = tmp_path / "out" / "records"
    copied = sorted(records.rglob("results.json"))
    assert len(copied) == len(first.collection.finished) == 7  # er and mope 0-2, pen 0; not the unfinished seed
    assert (records / "scenario_adaptation" / "metadrive" / "paper" / "mope" / "seed=2" / "results.json").exists()
    # The run folders are gone: the archive alone gives the same Table 1, and regenerating the report
    # into the folder it reads from leaves its records as they were.
    again = make_report(records, tmp_path / "out")
    rows = lambda rep: {r.method: {s: (v.mean, v.n) for s, v in r.success.items()} for r in rep.tables[
        ("scenario_adaptation", "metadrive", "paper")]}
    assert rows(again) == rows(first)
    assert sorted(records.rglob("results.json")) == copied


def test_a_new_seed_joins_the_archived_ones_and_a_run_in_both_counts_once(sweep, tmp_path):
    make_report(sweep, tmp_path / "old")
    live = tmp_path / "live"
    write(live / "er" / "seed=3", results("er", 3, success_matrix("er", 2)))
    write(live / "er" / "seed=0", results("er", 0, np.zeros((3, 3))))  # rerun of an archived seed: the live one wins
    rep = make_report([live, tmp_path / "old" / "records"], tmp_path / "new")
    er = {r.method: r for r in rep.tables[("scenario_adaptation", "metadrive", "paper")]}["er"]
    assert sorted(er.seeds) == [0, 1, 2, 3]
    expected = [0.0, 100 * success_matrix("er", 1)[-1, 0], 100 * success_matrix("er", 2)[-1, 0],
                100 * success_matrix("er", 2)[-1, 0]]
    assert er.success["intersection"].mean == pytest.approx(np.mean(expected))
    assert any("same experiment/backend/order/method/seed" in why for _, why in rep.collection.skipped)
    # Written into a folder whose records/ holds runs this report did not read: they stay, and a note says so.
    rep = make_report(live, tmp_path / "old")
    assert len(list((tmp_path / "old" / "records").rglob("results.json"))) == 8  # 7 old, er seed 3 new
    assert any("were not read by this report and are left as they were" in n and "mope/seed=1" in n for n in rep.notes)


def test_a_transcribed_final_row_counts_in_the_final_columns_and_pairs_but_not_in_forgetting(tmp_path):
    root = tmp_path / "runs"
    for seed in SEEDS:
        write(root / "mope" / f"seed={seed}", results("mope", seed, success_matrix("mope", seed)))
    lost = results("er", 0, success_matrix("er", 0), with_metrics=False)
    lost["matrices"] = {"success": [[None] * 3, [None] * 3, [0.5, 0.6, 0.7]]}
    lost["archived"] = {"source": "transcribed from a results page", "final_row_only": True}
    write(root / "er" / "seed=0", lost)
    write(root / "er" / "seed=1", results("er", 1, success_matrix("er", 1)))
    rep = make_report(root, tmp_path / "out")
    er = {r.method: r for r in rep.tables[("scenario_adaptation", "metadrive", "paper")]}["er"]
    assert er.success["intersection"].n == 2
    assert er.success["intersection"].mean == pytest.approx(100 * (0.5 + success_matrix("er", 1)[-1, 0]) / 2)
    assert er.cl["cl/forgetting"].n == 1  # the transcribed run has no earlier rows
    assert any("archived records" in n and "transcribed from a results page" in n for n in rep.notes)
    assert any("only the final row" in n for n in rep.notes)
    paired = (tmp_path / "out" / "report.md").read_text()
    assert "| mope | er | 2 |" in paired
    # The table says that er's forgetting covers one of its two seeds; mope's cells cover all of theirs.
    er_line = next(line for line in paired.splitlines() if line.startswith("| er | 2 |"))
    assert er_line.count("[1 of 2 seeds]") == 3  # forgetting, BWT, FWT; the average covers both seeds
    mope_line = next(line for line in paired.splitlines() if line.startswith("| mope | "))
    assert "seeds]" not in mope_line
    csv_rows = list(csv.DictReader(io.StringIO((tmp_path / "out" / "table1.csv").read_text())))
    er_csv = next(r for r in csv_rows if r["method"] == "er")
    assert (er_csv["forgetting_n_seeds"], er_csv["final_success_n_seeds"]) == ("1", "2")


def test_the_command_line_takes_several_folders(sweep, tmp_path, capsys):
    make_report(sweep, tmp_path / "old")
    assert main([str(sweep), str(tmp_path / "old" / "records"), "--out", str(tmp_path / "both")]) == 0
    assert (tmp_path / "both" / "table1.md").exists()
    assert main([str(sweep), str(tmp_path / "missing"), "--out", str(tmp_path / "x")]) == 2
    assert "missing is not a folder" in capsys.readouterr().err


def test_a_rerun_beside_its_record_says_whether_it_reproduced_cell_by_cell_and_episode_by_episode(tmp_path, capsys):
    """A live sweep read before the records it reran: each run found twice is compared exactly, not averaged."""
    def run(folder: Path, seed: int, R: np.ndarray, wins: list[bool], lr: float = 1e-3, loss: float = 0.0123,
            done: int | None = None, ret: float = 39.642959977595915) -> None:
        data = results("mope", seed, R, complete=done is None, done=done)
        data["identity"] = {"method": {"name": "mope", "lr": lr}, "seed": seed}
        data["matrices"]["return_"] = [[ret] * 3 if t < (done if done is not None else 3) else [None] * 3 for t in range(3)]
        data["task_stats"] = [{"task": TASKS[t], "loss_bc": loss + t} for t in range(done if done is not None else 3)]
        write(folder, data)
        eps = {s: [{"seed": 100000 + i, "success": w} for i, w in enumerate(wins)] for s in TASKS}
        for t in range(done if done is not None else 3):
            (folder / f"episodes_task_{t}.json").write_text(json.dumps(eps))

    old, live = tmp_path / "old", tmp_path / "live"
    R = success_matrix("mope", 1)
    wins = [True, False, True, True]
    for seed in range(5):
        run(old / f"seed={seed}", seed, R, wins)
    make_report(old, tmp_path / "published")
    run(live / "seed=0", 0, R, wins, ret=39.64295997759591)   # the same job again, returns summed in another order
    R1 = R.copy()
    R1[2, 1] -= 0.25
    run(live / "seed=1", 1, R1, [True, True, True, True], loss=0.0124)  # one cell, one episode, the losses differ
    run(live / "seed=2", 2, R, wins, lr=3e-4, ret=39.6)       # another config under the same seed
    run(live / "seed=3", 3, R, wins, done=1)                  # still running: compared on its first row
    run(live / "seed=4", 4, R, wins)                          # the same outcomes, but one episode's return moved
    eps = json.loads((live / "seed=4" / "episodes_task_2.json").read_text())
    eps["roundabout"][2]["return_"] = 12.345
    (live / "seed=4" / "episodes_task_2.json").write_text(json.dumps(eps))
    rep = make_report([live, tmp_path / "published" / "records"], tmp_path / "check")
    by_seed = {r.counted.seed: r for r in rep.reproductions}
    assert sorted(by_seed) == [0, 1, 2, 3, 4]
    assert by_seed[4].verdict == "differs" and by_seed[4].episode_diff == [(2, "roundabout", 100002)]
    assert by_seed[0].verdict == "reproduced" and by_seed[0].rows == 3
    assert by_seed[0].cells == 18  # success and return_: the crash cells are None in both
    assert by_seed[0].rounding == 9 and "(9 of these cells and losses equal up to float rounding only)" in by_seed[0].summary()
    assert by_seed[0].episodes == 3 * 3 * 4 and by_seed[0].losses == 3
    r1 = by_seed[1]
    assert r1.verdict == "differs"
    assert r1.cell_diff == [("success", 2, "circular", pytest.approx(R1[2, 1]), pytest.approx(R[2, 1]))]
    assert [(t, s, e) for t, s, e in r1.episode_diff if s == "intersection"] == [(0, "intersection", 100001),
                                                                                 (1, "intersection", 100001),
                                                                                 (2, "intersection", 100001)]
    assert len(r1.loss_diff) == 3
    assert "1 cells differ: success[2, circular]" in r1.summary()
    assert by_seed[2].verdict == "different config" and by_seed[2].identity_diff == ["method"]
    # The unfinished rerun counts nowhere in the tables, and its one row is compared with the record.
    assert by_seed[3].verdict == "reproduced" and by_seed[3].rows == 1 and by_seed[3].counted.finished
    assert not by_seed[3].other.finished
    mope = {r.method: r for r in rep.tables[("scenario_adaptation", "metadrive", "paper")]}["mope"]
    assert mope.success["circular"].n == 5  # seeds 0-2 and 4 from the live folder, seed 3 from the records
    text = (tmp_path / "check" / "report.md").read_text()
    assert "2 reproduced, 2 differ, 1 with another config." in text
    rows = list(csv.DictReader(io.StringIO((tmp_path / "check" / "reproductions.csv").read_text())))
    assert {(r["seed"], r["verdict"], r["differing_cells"], r["differing_episodes"]) for r in rows} == {
        ("0", "reproduced", "0", "0"), ("1", "differs", "1", "9"), ("2", "different config", "9", "0"),
        ("3", "reproduced", "0", "0"), ("4", "differs", "0", "1")}
    capsys.readouterr()
    assert main([str(live), str(tmp_path / "published" / "records"), "--out", str(tmp_path / "cli")]) == 0
    out = capsys.readouterr().out
    assert "runs found twice (5)" in out and "mope, seed 2 (scenario_adaptation · metadrive · paper): different config" in out
    assert "same experiment/backend/order/method/seed" not in out  # listed with their comparison, not as skipped
    # A report of one folder finds nothing twice and writes no reproductions file.
    assert not make_report(old, tmp_path / "alone").reproductions
    assert not (tmp_path / "alone" / "reproductions.csv").exists()


def test_a_rerun_of_a_record_without_identity_says_the_identity_was_not_checked(tmp_path):
    from mope.report import Run, compare

    R = success_matrix("er", 0)
    a, b = results("er", 0, R), results("er", 0, R)
    a["identity"] = {"seed": 0}
    rep = compare(Run(tmp_path / "a.json", a), Run(tmp_path / "b.json", b))  # b: a record with an empty identity
    assert rep.verdict == "reproduced" and rep.identity_diff is None
    assert rep.summary().endswith("identity not checked (a record without one)")
    b["matrices"]["success"][2][0] = 0.123456789
    assert f"success[2, intersection] {R[2, 0]:.10g} vs 0.123456789" in compare(Run(tmp_path / "a.json", a),
                                                                   Run(tmp_path / "b.json", b)).summary()
