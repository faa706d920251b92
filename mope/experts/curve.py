"""An expert's learning curve from its TensorBoard logs, as a PNG and a CSV.

    python -m mope.experts.curve runs/experts/metadrive/intersection [--out experts/metadrive/intersection]

Reads every event file in ``<out_dir>/logs/`` (a resumed run adds one per start), keeps the last
value logged at each frame count, and plots the periodic held-out evaluation (``eval/success``,
``eval/crash``, ``eval/out_of_road``; ``eval_ema/success`` of the actor's moving average where
``expert.actor_ema`` kept one) and the rolling training success against frames. The wall
time is summed over the runs' logging intervals, leaving out gaps longer than ``--gap`` seconds
(the time a run was stopped).
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from mope.plotting import figure, label_axes, write_png

TAGS = ("eval/success", "eval/crash", "eval/out_of_road", "eval/return", "train/success",
        "eval_ema/success")  # the last: the actor's moving average (expert.actor_ema), where the run kept one


def read_scalars(log_dir: Path) -> dict[str, list[tuple[int, float, float]]]:
    """``tag -> [(step, value, wall_time)]`` over all event files, one value per step (the last written)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out: dict[str, dict[int, tuple[float, float]]] = {}
    files = sorted(Path(log_dir).glob("events.out.tfevents.*"))
    if not files:
        raise FileNotFoundError(f"no TensorBoard event files in {log_dir}; was the expert trained with a logger?")
    for f in files:
        acc = EventAccumulator(str(f), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in acc.Tags().get("scalars", []):
            for ev in acc.Scalars(tag):
                out.setdefault(tag, {})[int(ev.step)] = (float(ev.value), float(ev.wall_time))
    return {tag: [(s, v, w) for s, (v, w) in sorted(d.items())] for tag, d in out.items()}


def active_wall_time(points: list[tuple[int, float, float]], gap: float) -> float:
    """Seconds between consecutive log points, leaving out gaps longer than ``gap`` (stops)."""
    walls = sorted(w for _, _, w in points)
    return float(sum(b - a for a, b in zip(walls, walls[1:]) if 0 < b - a <= gap))


def write_curve(out_dir: Path, dest: Path, gap: float = 600.0) -> dict:
    scalars = read_scalars(Path(out_dir) / "logs")
    dest.mkdir(parents=True, exist_ok=True)
    with open(dest / "learning_curve.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["tag", "frames", "value"])
        for tag in TAGS:
            for s, v, _ in scalars.get(tag, []):
                w.writerow([tag, s, f"{v:.6g}"])
    fig = figure(7, 3.6, layout=None, dpi=110)
    ax = fig.add_subplot(1, 1, 1)
    styles = {"eval/success": ("C2", "-o"), "eval/crash": ("C3", "-"), "eval/out_of_road": ("C1", "-"),
              "train/success": ("C0", ":"), "eval_ema/success": ("C4", "-s")}
    for tag, (color, style) in styles.items():
        pts = scalars.get(tag, [])
        if pts:
            ax.plot([s / 1000 for s, _, _ in pts], [v for _, v, _ in pts], style, color=color, ms=3, lw=1.2, label=tag)
    label_axes(ax, "frames (thousands)", "rate", (-0.02, 1.02))
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(f"{Path(out_dir).name}: held-out evaluations during training (few episodes each)", fontsize=9)
    fig.tight_layout()
    write_png(dest / "learning_curve.png", fig)
    any_tag = scalars.get("train/fps") or scalars.get("train/success") or next(iter(scalars.values()))
    frames = max(s for s, _, _ in any_tag)
    return {"frames": frames, "wall_time_s": active_wall_time(any_tag, gap)}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out_dir", type=Path, help="the expert's training folder (expert.out_dir)")
    ap.add_argument("--out", type=Path, default=None, help="where the PNG and CSV go (default: out_dir)")
    ap.add_argument("--gap", type=float, default=600.0, help="longest logging gap counted as training time (s)")
    a = ap.parse_args(argv)
    info = write_curve(a.out_dir, a.out or a.out_dir, a.gap)
    print(f"{a.out_dir}: {info['frames']} frames logged, about {info['wall_time_s'] / 3600:.2f} h of training wall time")


if __name__ == "__main__":
    main()
