"""The expert learning-curve tool reads every event file of a resumed run (last value per step wins)."""

import csv

from mope.experts.curve import active_wall_time, write_curve


def test_curve_merges_resumed_logs_and_writes_png_and_csv(tmp_path):
    from torch.utils.tensorboard import SummaryWriter

    logs = tmp_path / "expert" / "logs"
    first = SummaryWriter(str(logs), filename_suffix=".a")
    for step, v in ((1000, 0.0), (2000, 0.5)):
        first.add_scalar("eval/success", v, step, walltime=100.0 + step / 100)
        first.add_scalar("train/success", v / 2, step, walltime=100.0 + step / 100)
    first.close()
    second = SummaryWriter(str(logs), filename_suffix=".b")  # the resumed run repeats step 2000
    for step, v in ((2000, 0.6), (3000, 0.9)):
        second.add_scalar("eval/success", v, step, walltime=5000.0 + step / 100)
        second.add_scalar("train/success", v / 2, step, walltime=5000.0 + step / 100)
    second.close()
    info = write_curve(tmp_path / "expert", tmp_path / "out", gap=60.0)
    rows = list(csv.DictReader(open(tmp_path / "out" / "learning_curve.csv")))
    ev = [(int(r["frames"]), float(r["value"])) for r in rows if r["tag"] == "eval/success"]
    assert ev == [(1000, 0.0), (2000, 0.6), (3000, 0.9)]
    assert (tmp_path / "out" / "learning_curve.png").stat().st_size > 1000
    assert info["frames"] == 3000
    # steps 1000 / 2000 (resumed run's) / 3000 were logged at 110 s, 5020 s, 5030 s: the stop is left out
    assert abs(info["wall_time_s"] - 10.0) < 1e-6


def test_active_wall_time_leaves_out_long_gaps():
    pts = [(1, 0.0, 0.0), (2, 0.0, 10.0), (3, 0.0, 1000.0), (4, 0.0, 1005.0)]
    assert active_wall_time(pts, gap=60.0) == 15.0
