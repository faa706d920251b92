"""``stage=expert_eval``: an expert's held-out success on many episodes, in parallel workers.

    python train.py stage=expert_eval scenario=intersection expert_eval.episodes=200

Plays ``expert_eval.episodes`` episodes on the scenario's held-out seeds (from the
``expert_eval.offset``-th on: select among snapshots on one block of seeds, report on another) with
the expert's deterministic action and writes ``eval.json`` next to its ``policy.pt`` (success, crash,
out-of-road and time-out rates, mean return, the frames it was trained on, its sha256, and every
episode's outcome by seed in ``episodes_detail``): the figures a shipped expert is quoted with.
"""

from __future__ import annotations

import json
from pathlib import Path

from omegaconf import DictConfig

from mope.config import protocol_name, require, to_container
from mope.envs.scenarios import scenario_from_config
from mope.eval import EpisodeRunner, episode_details, eval_jobs, summarize
from mope.experts.checkpoint import eval_file_name, file_sha256, load_policy
# ExpertActor lives with the labelers; it is imported from here too (expert selection, the benchmarks).
from mope.experts.labelers import ExpertActor, RoutedLabeler, shipped_paths
from mope.io import atomic_write_text

__all__ = ["ExpertActor", "run_expert_eval"]


def run_expert_eval(cfg: DictConfig, run_dir: Path) -> dict:
    """Evaluates ``expert_eval.policy`` (default: this scenario's ``policy.pt``; ``routed``: the shipped
    experts routed by route segment, the case-generalization labeler) on held-out seeds."""
    ev = cfg.expert_eval
    require(isinstance(ev.episodes, int) and ev.episodes > 0, "expert_eval.episodes",
            f"got {ev.episodes!r}; it must be a positive integer")
    offset = ev.get("offset", 0)
    require(isinstance(offset, int) and offset >= 0, "expert_eval.offset", f"got {offset!r}; it must be an integer >= 0")
    spec = scenario_from_config(cfg)
    env_cfg = to_container(cfg.env)
    backend = env_cfg.pop("backend")
    if ev.get("policy") == "routed":
        # The shipped experts, each state driven by the expert of its route segment: the default
        # case-generalization labeler (mope.experts.labelers.RoutedLabeler).
        paths = shipped_paths(backend, ("intersection", "circular", "roundabout"), "expert_eval.policy")
        actor_ = RoutedLabeler(paths, key="expert_eval.policy")
        path, info, sha = "routed", {"frames": 0}, {k: file_sha256(v) for k, v in paths.items()}
    else:
        path = Path(ev.policy) if ev.get("policy") else Path(cfg.expert.out_dir) / "policy.pt"
        actor, info = load_policy(path)
        actor_, sha = ExpertActor(actor), file_sha256(path)
    with EpisodeRunner(backend, env_cfg, int(ev.num_workers)) as runner:
        results = runner.run(actor_, eval_jobs([spec], int(ev.episodes), offset), desc=f"expert {spec.name}")
    row = summarize(results)[spec.name]
    out = {
        "policy": str(path), "policy_sha256": sha, "frames": int(info.get("frames", 0)),
        "scenario": spec.name, "backend": backend,
        "eval_seeds": [spec.eval_seeds.start + offset, spec.eval_seeds.start + offset + int(ev.episodes)], **row,
        # every episode's outcome, so that a cloned policy is set against the expert on its very episodes
        "episodes_detail": episode_details(results),
    }
    out["protocol"] = protocol = protocol_name(cfg)
    if ev.get("write_eval_json", True) and path != "routed":  # `routed` has no policy file to sit beside
        # eval.json under the held-out protocol, eval-<protocol>.json under another one
        target = path.with_name(eval_file_name(protocol))
        out.update(_kept_from(target, sha))
        atomic_write_text(target, json.dumps(out, indent=2))
    atomic_write_text(Path(run_dir) / "expert_eval.json", json.dumps(out, indent=2))
    print(f"expert {path} ({out['frames']} frames) on {spec.name} / {backend}, {row['episodes']} held-out episodes: "
          f"success {row['success']:.3f}, crash {row['crash']:.3f}, out of road {row['out_of_road']:.3f}, "
          f"timeout {row['timeout']:.3f}, return {row['return_']:.1f}")
    return out


#: What a new quote of the same policy file keeps from the quote it replaces.
_KEPT = ("source", "selection")
_EARLIER = ("success", "crash", "out_of_road", "timeout", "episodes", "eval_seeds")


def _kept_from(target: Path, sha: str) -> dict:
    """From the quote ``target`` holds now, when it quotes the same file (``sha``): how the file was
    chosen (``source``, ``selection``) and, in ``earlier_quotes``, the earlier quotes' figures (newest
    last), so that quoting an expert again loses nothing written before."""
    try:
        old = json.loads(target.read_text())
    except (OSError, ValueError):
        return {}
    if old.get("policy_sha256") != sha:
        return {}
    kept = {k: old[k] for k in _KEPT if k in old}
    kept["earlier_quotes"] = list(old.get("earlier_quotes", [])) + [
        {k: old[k] for k in _EARLIER if k in old}]
    return kept
