"""The mean of a training run's consecutive actor snapshots, as a policy file of its own.

    python -m mope.experts.average runs/experts/metadrive/roundabout_noise --frames 155000:175000

SAC's actor swings from one evaluation to the next (a MetaDrive roundabout run went from 0.66 to 0.04
on 50 held-out episodes within 5,000 frames). Averaging the weights of the snapshots in a window of
frames (stochastic weight averaging, Izmailov et al. 2018; Nikishin et al. 2018 for RL) gives an
actor near the middle of the region the run wandered over. The file is written to
``<out_dir>/averages/policy_avg_<first>_<last>.pt`` (or ``--out``) in the format of every other
policy file, with ``averaged_from`` listing its snapshots, so that
``stage=expert_select 'expert_select.files=[averages/policy_avg_…pt, …]'`` ranks it beside the
single snapshots and can ship it. It is not evaluated here: its ``eval`` is empty.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from mope.errors import CheckpointError
from mope.experts.checkpoint import atomic_torch_save, file_sha256, load_policy_info

# Fields that must agree across the averaged snapshots (the same actor architecture and expert).
SAME = ("obs_dim", "action_dim", "action_low", "action_high", "hidden", "activation", "config")


def snapshot_frames(path: Path) -> int:
    """``snapshots/policy_00155000.pt`` -> 155000."""
    return int(path.stem.rsplit("_", 1)[-1])


def window_snapshots(out_dir: Path, first: int, last: int) -> list[Path]:
    """The run's snapshots with ``first <= frames <= last``, oldest first."""
    snaps = out_dir / "snapshots"
    if not snaps.is_dir():
        raise FileNotFoundError(f"{snaps} does not exist; train the expert with `expert.eval.keep_snapshots=true` "
                                f"(the default) first")
    found = sorted((p for p in snaps.glob("policy_*.pt") if first <= snapshot_frames(p) <= last),
                   key=snapshot_frames)
    if len(found) < 2:
        have = sorted(snapshot_frames(p) for p in snaps.glob("policy_*.pt"))
        span = f"{have[0]}–{have[-1]}" if have else "none"
        raise ValueError(f"--frames {first}:{last}: {len(found)} snapshot(s) of {snaps} in that window, at least 2 "
                         f"are needed (snapshots held: {span} frames)")
    return found


def average_policies(paths: list[Path]) -> dict:
    """A policy file's fields whose actor is the element-wise mean of ``paths``' actors.

    Raises:
        CheckpointError: naming the file and field when two snapshots are not the same actor
        architecture or expert configuration.
    """
    infos = [load_policy_info(p) for p in paths]
    ref = infos[0]
    for path, info in zip(paths[1:], infos[1:]):
        for key in SAME:
            if info.get(key) != ref.get(key):
                raise CheckpointError(f"{path}: `{key}` differs from {paths[0]}'s; only snapshots of one training "
                                      f"run can be averaged")
        if set(info["actor"]) != set(ref["actor"]):
            raise CheckpointError(f"{path}: its actor's parameters differ from {paths[0]}'s")
    actor = {k: torch.stack([i["actor"][k].float() for i in infos]).mean(0).to(ref["actor"][k].dtype)
             for k in ref["actor"]}
    return {**{k: v for k, v in infos[-1].items() if k not in ("actor", "eval")}, "actor": actor, "eval": {},
            "averaged_from": [{"file": f"{p.parent.name}/{p.name}", "frames": int(i.get("frames", 0)),
                               "sha256": file_sha256(p)} for p, i in zip(paths, infos)]}


def parse_window(text: str) -> tuple[int, int]:
    try:
        first, last = (int(x) for x in text.split(":"))
    except ValueError:
        raise SystemExit(f"--frames {text!r}: expected FIRST:LAST in frames, e.g. 155000:175000") from None
    if first > last:
        raise SystemExit(f"--frames {text!r}: FIRST must not be above LAST")
    return first, last


def main(argv: list[str] | None = None) -> Path:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out_dir", type=Path, help="the training run's folder (expert.out_dir)")
    ap.add_argument("--frames", required=True, help="FIRST:LAST, the window of snapshot frame counts (inclusive)")
    ap.add_argument("--out", type=Path, default=None,
                    help="file to write (default <out_dir>/averages/policy_avg_<FIRST>_<LAST>.pt)")
    args = ap.parse_args(argv)
    first, last = parse_window(args.frames)
    paths = window_snapshots(args.out_dir, first, last)
    avg = average_policies(paths)
    lo, hi = snapshot_frames(paths[0]), snapshot_frames(paths[-1])
    out = args.out or args.out_dir / "averages" / f"policy_avg_{lo:08d}_{hi:08d}.pt"
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_torch_save(avg, out)
    print(f"{out}: the mean of {len(paths)} snapshots, {lo}–{hi} frames")
    return out


if __name__ == "__main__":
    main()
