"""The plotting primitives: the shared axis style, and the PNG write (resolution, no temporary file left)."""

import struct

from mope.plotting import colors, figure, label_axes, write_png


def png_size(path) -> tuple[int, int]:
    """(width, height) in pixels from the PNG's IHDR chunk."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def test_label_axes_sets_labels_limits_and_grid():
    ax = figure(4, 3).add_subplot()
    label_axes(ax, "iteration", "success (%)", (-2, 102))
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("iteration", "success (%)")
    assert ax.get_ylim() == (-2, 102)
    assert ax.xaxis.get_gridlines()[0].get_visible()


def test_write_png_renders_at_the_figure_or_the_given_resolution(tmp_path):
    fig = figure(4, 2.5, layout=None, dpi=50)
    fig.add_subplot().plot([0, 1], [1, 0], color=colors(3)[2])
    assert write_png(tmp_path / "own.png", fig) == tmp_path / "own.png"
    assert png_size(tmp_path / "own.png") == (200, 125)  # the figure's own dpi
    write_png(tmp_path / "sub" / "given.png", fig, dpi=100)  # the folder is made
    assert png_size(tmp_path / "sub" / "given.png") == (400, 250)
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == ["given.png", "own.png"]


def test_colors_cycle_through_ten():
    c = colors(12)
    assert len(c) == 12 and len(set(c[:10])) == 10 and c[10] == c[0]
