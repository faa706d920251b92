"""``stage=expert_select``: pick the expert to ship among a training run's snapshots, then quote it
on episodes the choice never saw.

    python train.py stage=expert_select scenario=intersection env=metadrive

SAC's held-out success swings from one evaluation to the next, and the trainer's evaluations are
short (``expert.eval.episodes``, 10 by default), so its ``policy_best.pt`` is picked on noise. This
stage takes the ``expert_select.candidates`` actors with the best training-time evaluation among
``${expert.out_dir}/snapshots/``, ``policy_best.pt`` and ``policy.pt`` (the same actor counted once;
``expert_select.files`` names the candidates instead),
plays each on the held-out seeds ``[0, select_episodes)``, keeps the best (success, then return),
and plays that one again on the next ``report_episodes`` held-out seeds, which the choice did not
see: those are the figures ``eval.json`` quotes. With ``expert_select.ship=true`` the chosen
``policy.pt`` and ``eval.json`` are written to ``experts/<backend>/<scenario>/``, the folder
``dataset.expert=auto`` reads first.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from omegaconf import DictConfig

from mope.config import ConfigError, require, to_container
from mope.envs.scenarios import scenario_from_config
from mope.eval import EpisodeRunner, episode_details, eval_jobs, summarize
from mope.experts.checkpoint import file_sha256, load_policy
from mope.experts.evaluate import ExpertActor
from mope.io import atomic_write, atomic_write_text


def actor_digest(actor_state: dict) -> str:
    """A hash of an actor's weights (two files of the same actor differ in their metadata)."""
    import hashlib

    h = hashlib.sha256()
    for k in sorted(actor_state):
        h.update(k.encode())
        h.update(actor_state[k].detach().contiguous().numpy().tobytes())
    return h.hexdigest()


def candidate_policies(out_dir: Path, files: list[str] | None = None) -> list[tuple[Path, dict]]:
    """Every distinct actor of a training run (``files``: only these, relative to ``out_dir``) with
    its ``frames``, the training-time ``eval`` stored with it and its file's ``sha256``; newest first."""
    if files:
        paths = [out_dir / f for f in files]
        for path in paths:
            if not path.is_file():
                raise ConfigError(f"config key `expert_select.files`: {path} does not exist")
    else:
        paths = sorted((out_dir / "snapshots").glob("policy_*.pt"), reverse=True)
        paths += [out_dir / "policy_best.pt", out_dir / "policy.pt"]
    seen, out = set(), []
    for path in paths:
        if not path.is_file():
            continue
        _, info = load_policy(path)
        digest = actor_digest(info["actor"])
        if digest in seen:
            continue
        seen.add(digest)
        out.append((path, {"frames": int(info.get("frames", 0)), "eval": info.get("eval") or {},
                           "sha256": file_sha256(path)}))
    return out


def rank_key(info: dict) -> tuple[float, float, int]:
    """Training-time ranking: the evaluation's success, then its return, then the later actor."""
    ev = info["eval"]
    return (float(ev.get("eval/success", 0.0)), float(ev.get("eval/return", 0.0)), info["frames"])


def run_expert_select(cfg: DictConfig, run_dir: Path) -> dict:
    sel = cfg.expert_select
    for key in ("candidates", "select_episodes", "report_episodes"):
        v = sel.get(key)
        require(isinstance(v, int) and not isinstance(v, bool) and v > 0, f"expert_select.{key}",
                f"got {v!r}; it must be an integer > 0")
    out_dir = Path(str(cfg.expert.out_dir))
    files = list(sel.files) if sel.get("files") else None
    found = candidate_policies(out_dir, files)
    if not found:
        raise ConfigError(f"config key `expert.out_dir`: {out_dir} holds no policy.pt, policy_best.pt or "
                          f"snapshots/policy_*.pt; train the expert first with `python train.py stage=expert "
                          f"scenario={cfg.scenario} env={cfg.env.backend}`")
    chosen = found if files else sorted(found, key=lambda c: rank_key(c[1]), reverse=True)[: int(sel.candidates)]
    spec = scenario_from_config(cfg)
    env_cfg = to_container(cfg.env)
    backend = env_cfg.pop("backend")
    n_sel, n_rep = int(sel.select_episodes), int(sel.report_episodes)
    select_jobs, report_jobs = eval_jobs([spec], n_sel, 0), eval_jobs([spec], n_rep, n_sel)  # both fit, or fail now
    rows = []
    with EpisodeRunner(backend, env_cfg, int(sel.num_workers)) as runner:
        for path, info in chosen:
            actor, _ = load_policy(path)
            res = summarize(runner.run(ExpertActor(actor), select_jobs, desc=f"select {path.name}"))[spec.name]
            rows.append({"file": path.name, "frames": info["frames"], "sha256": info["sha256"],
                         "train_eval_success": info["eval"].get("eval/success"), **res})
            print(f"  {path.name} ({info['frames']} frames): success {res['success']:.3f} on held-out seeds "
                  f"[0, {n_sel}) (training-time eval {info['eval'].get('eval/success')})")
        best = max(range(len(rows)), key=lambda i: (rows[i]["success"], rows[i]["return_"], rows[i]["frames"]))
        best_path, best_info = chosen[best]
        actor, _ = load_policy(best_path)
        played = runner.run(ExpertActor(actor), report_jobs, desc=f"report {best_path.name}")
        report = {**summarize(played)[spec.name], "episodes_detail": episode_details(played)}
    result = {
        "scenario": spec.name, "backend": backend, "frames": best_info["frames"],
        "policy_sha256": best_info["sha256"], "source": best_path.name,
        "eval_seeds": [spec.eval_seeds.start + n_sel, spec.eval_seeds.start + n_sel + n_rep], **report,
        "selection": {"eval_seeds": [spec.eval_seeds.start, spec.eval_seeds.start + n_sel], "candidates": rows},
    }
    if sel.ship:
        from mope.experts.datasets import shipped_expert

        target = shipped_expert(backend, spec.name)
        atomic_write(target, lambda tmp: shutil.copyfile(best_path, tmp))
        result["policy"] = str(Path("experts") / backend / spec.name / "policy.pt")
        atomic_write_text(target.with_name("eval.json"), json.dumps(result, indent=2))
    else:
        result["policy"] = str(best_path)
    atomic_write_text(Path(run_dir) / "expert_select.json", json.dumps(result, indent=2))
    print(f"chose {best_path.name} ({best_info['frames']} frames); on {n_rep} further held-out episodes: success "
          f"{report['success']:.3f}, crash {report['crash']:.3f}, out of road {report['out_of_road']:.3f}, "
          f"timeout {report['timeout']:.3f}" + (f"; shipped to {result['policy']}" if sel.ship else ""))
    return result
